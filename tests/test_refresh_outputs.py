"""notebooks/refresh_outputs.py: the stored form of a re-executed notebook, the sliced shell wait,
and a real run on a small notebook with a widget cell (a kernel starts; a few seconds)."""
from __future__ import annotations

import asyncio
import importlib.util
import time
from pathlib import Path
from queue import Empty

import nbformat
import pytest
from nbclient.exceptions import CellExecutionError

from ocsop_lite.io_utils import _UMASK

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("refresh_outputs", REPO / "notebooks" / "refresh_outputs.py")
refresh_outputs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(refresh_outputs)


def _executed_like_nbclient() -> tuple[nbformat.NotebookNode, nbformat.NotebookNode]:
    """A stored notebook and what nbclient makes of it: timing metadata, widget state, the
    kernel's language_info."""
    v4 = nbformat.v4
    original = v4.new_notebook(metadata={"kernelspec": {"display_name": "Python 3", "language": "python",
                                                         "name": "python3"},
                                         "language_info": {"name": "python"}})
    original.cells = [v4.new_markdown_cell("# title"), v4.new_code_cell("w.interact(f, x=3)"),
                      v4.new_code_cell("print(1)", metadata={"tags": ["keep"]})]
    executed = nbformat.reads(nbformat.writes(original), as_version=4)
    executed.metadata["language_info"] = {"name": "python", "version": "3.11.7", "mimetype": "text/x-python"}
    executed.metadata["widgets"] = {"application/vnd.jupyter.widget-state+json": {"state": {}}}
    view = {"text/plain": "interactive(children=(IntSlider(value=3),))",
            refresh_outputs.WIDGET_VIEW: {"version_major": 2, "version_minor": 0, "model_id": "abc"}}
    executed.cells[1].outputs = [v4.new_output("display_data", data=view)]
    executed.cells[1].metadata["execution"] = {"iopub.status.busy": "2026-12-24T08:03:04.524192Z"}
    executed.cells[2].outputs = [v4.new_output("stream", name="stdout", text="1\n"),
                                 v4.new_output("stream", name="stdout", text="2\n"),     # a later flush
                                 v4.new_output("stream", name="stderr", text="w\n"),
                                 v4.new_output("stream", name="stdout", text="3\n"),
                                 v4.new_output("display_data", data={"text/plain": "fig"}),
                                 v4.new_output("stream", name="stdout", text="4\n")]
    executed.cells[2].metadata["execution"] = {"shell.execute_reply": "2026-12-24T08:03:04.618792Z"}
    return original, executed


def test_normalise_drops_timing_and_widget_state_and_keeps_the_rest():
    original, executed = _executed_like_nbclient()
    before = nbformat.writes(executed)
    nb = refresh_outputs.normalise(executed, original)
    assert nbformat.writes(executed) == before                       # the input is not changed
    assert nb.metadata == original.metadata                          # the file's own metadata, no widgets
    assert all("execution" not in c.metadata for c in nb.cells)
    assert nb.cells[2].metadata == {"tags": ["keep"]}                # other cell metadata kept
    assert nb.cells[1].outputs[0].data == {"text/plain": "interactive(children=(IntSlider(value=3),))"}
    # consecutive outputs of one stream become one (as JupyterLab shows them); order is kept
    assert [(o.output_type, o.get("name"), o.get("text", o.get("data"))) for o in nb.cells[2].outputs] == [
        ("stream", "stdout", "1\n2\n"), ("stream", "stderr", "w\n"), ("stream", "stdout", "3\n"),
        ("display_data", None, {"text/plain": "fig"}), ("stream", "stdout", "4\n")]
    assert refresh_outputs.changed_cells(original, nb) == [nb.cells[1].id, nb.cells[2].id]
    assert refresh_outputs.changed_cells(nb, nb) == []


@pytest.mark.parametrize("path", sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb")), ids=lambda p: p.name[:2])
def test_the_stored_notebooks_are_in_the_stored_form(path):
    """Normalising a stored notebook gives back its bytes: no widget state, no timing metadata,
    nbformat's layout with a final newline."""
    raw = path.read_text(encoding="utf-8")
    nb = nbformat.reads(raw, as_version=4)
    assert refresh_outputs.stored_text(refresh_outputs.normalise(nb, nb)) == raw, path.name


def test_sliced_get_msg_keeps_the_channel_contract():
    calls = []

    def fake(replies):
        async def get_msg(timeout=None):
            calls.append(timeout)
            await asyncio.sleep(min(timeout, 0.01))
            r = replies.pop(0) if replies else None
            if r is None:
                raise Empty
            return r
        return get_msg

    # a reply that only a later slice sees: returned, after asking in slices of at most 0.05 s
    calls.clear()
    get = refresh_outputs.sliced_get_msg(fake([None, None, {"msg": 1}]), slice_s=0.05)
    assert asyncio.run(get(timeout=10)) == {"msg": 1}
    assert len(calls) == 3 and all(t <= 0.05 for t in calls)
    # no reply: queue.Empty once the whole timeout has passed, not after the first slice
    calls.clear()
    get = refresh_outputs.sliced_get_msg(fake([]), slice_s=0.05)
    t0 = time.monotonic()
    with pytest.raises(Empty):
        asyncio.run(get(timeout=0.2))
    assert time.monotonic() - t0 >= 0.2 and len(calls) >= 4
    # timeout=None waits for ever: it keeps asking until a reply comes
    calls.clear()
    get = refresh_outputs.sliced_get_msg(fake([None] * 5 + [{"msg": 2}]), slice_s=0.05)
    assert asyncio.run(get(timeout=None)) == {"msg": 2} and len(calls) == 6


def _small_notebook(path: Path, second_cell: str) -> bytes:
    v4 = nbformat.v4
    nb = v4.new_notebook(metadata={"kernelspec": {"display_name": "Python 3", "language": "python",
                                                   "name": "python3"}, "language_info": {"name": "python"}})
    nb.cells = [v4.new_code_cell("import ipywidgets as w\nw.interact(lambda x: print(x * 2), x=3);"),
                v4.new_code_cell(second_cell)]
    for i, c in enumerate(nb.cells):
        c.id = f"cell-{i}"
    text = refresh_outputs.stored_text(nb)
    path.write_text(text, encoding="utf-8")
    return text.encode()


def test_refresh_runs_a_widget_notebook_and_stores_it_normalised(tmp_path):
    path = tmp_path / "99_small.ipynb"
    _small_notebook(path, "print('after', 1 + 1)")
    changed = refresh_outputs.refresh(path, timeout=120)
    assert changed == ["cell-0", "cell-1"]
    raw = path.read_text(encoding="utf-8")
    nb = nbformat.reads(raw, as_version=4)
    assert [o.get("text") for o in nb.cells[1].outputs] == ["after 2\n"]
    first = nb.cells[0].outputs
    assert any(o.output_type == "display_data" and "interactive(" in o.data["text/plain"] for o in first)
    assert refresh_outputs.WIDGET_VIEW not in raw and "widget-state" not in raw and '"execution"' not in raw
    assert nb.metadata == {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
                           "language_info": {"name": "python"}}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["99_small.ipynb"]        # no temp file left
    assert path.stat().st_mode & 0o777 == 0o666 & ~_UMASK                          # not mkstemp's 0600
    assert refresh_outputs.refresh(path, timeout=120) == []                           # a second run: same outputs
    assert path.read_text(encoding="utf-8") == raw


def test_refresh_leaves_the_file_as_it_was_when_a_cell_fails(tmp_path):
    path = tmp_path / "98_fails.ipynb"
    before = _small_notebook(path, "raise ValueError('the file must stay as it was')")
    with pytest.raises(CellExecutionError, match="the file must stay as it was"):
        refresh_outputs.refresh(path, timeout=120)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["98_fails.ipynb"]
