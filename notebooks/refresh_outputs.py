"""Re-execute notebooks and store their new outputs the way this repository keeps them.

    python notebooks/refresh_outputs.py 05 07          # or notebook file names; no argument: all seven
    python notebooks/refresh_outputs.py --no-execute   # only bring the files to the stored form

Use it after a change of the package or of ``data_samples/`` that moves what a notebook prints
or draws: nbval (``pytest``) then compares the cells marked ``# NBVAL_CHECK_OUTPUT`` with the
new stored outputs. Each notebook runs in a fresh kernel with ``notebooks/`` as its working
directory, as nbval runs it. The file is written only when every cell ran without error, to a
temporary file beside it that then replaces it, so a failed run leaves the notebook as it was.
``--no-execute`` applies the stored form below to the files as they are (after an edit in
JupyterLab, which can save widget state into a notebook); tests/test_refresh_outputs.py checks
that every notebook is in that form.

The stored form (what ``normalise`` does to the executed notebook):
- no ``execution`` timing metadata in the cells (nbclient writes it; it changes on every run);
- no widget state: no notebook-level ``widgets`` metadata and no
  ``application/vnd.jupyter.widget-view+json`` output. nbval's bare kernel has no widget front
  end, and JupyterLab shows a stored view whose model is gone as an error ("model not found").
  The ``text/plain`` line of each ``interact`` output stays; JupyterLab builds the live widget
  again when the cell is run;
- the notebook-level metadata of the file as it was (kernelspec, the bare ``language_info``),
  not the executing kernel's, which names this machine's Python patch version;
- consecutive stream outputs of one stream in one output, as JupyterLab shows them: where the
  kernel cuts a cell's stdout depends on when it flushed (nbval merges them before comparing);
- written as ``nbformat.writes`` writes it, with a final newline (the files' existing form).

We chose to work around a stall of nbclient 0.11 with ipywidgets (upstream: jupyter/nbclient
issue 312, open): after a cell that opens widget comms, nbclient's wait for the cell's shell
reply sometimes does not wake when the reply arrives and returns only at the cell's timeout.
Measured here on a two-cell notebook (an ``interact``, then a ``print``), 1.2-1.7 s a run:
with a 15 s cell timeout 3 of 16 runs took 16.3 s, with a 6 s timeout 1 of 20 took 7.3 s, and
with a 600 s timeout a notebook stalls 10 minutes. ``SlicedWaitClient`` asks the shell channel
in slices of 0.5 s up to the same deadline, which picks up the waiting reply: 0 of the same
16 + 20 runs stalled (at most 2.0 s).
"""
from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path
from queue import Empty

import nbformat
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

from ocsop_lite.io_utils import atomic_write_bytes

NOTEBOOKS = Path(__file__).resolve().parent
WIDGET_VIEW = "application/vnd.jupyter.widget-view+json"
SLICE_S = 0.5


def sliced_get_msg(get_msg, slice_s: float = SLICE_S):
    """Wrap an async ``channel.get_msg(timeout=...)``: the same contract (the message, or
    ``queue.Empty`` once ``timeout`` seconds have passed; ``None`` waits for ever), asked in
    slices of at most ``slice_s`` seconds, so a missed wake-up costs one slice."""
    async def get(timeout: float | None = None, **kwargs):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = slice_s if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                return await get_msg(timeout=min(slice_s, left), **kwargs)
            except Empty:
                if deadline is not None and time.monotonic() >= deadline:
                    raise
    return get


class SlicedWaitClient(NotebookClient):
    """nbclient's ``NotebookClient`` whose shell-channel waits are sliced (see the module
    docstring); nothing else changes."""

    async def async_start_new_kernel_client(self):
        kc = await super().async_start_new_kernel_client()
        kc.shell_channel.get_msg = sliced_get_msg(kc.shell_channel.get_msg)
        return kc


def normalise(executed: nbformat.NotebookNode, original: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """The executed notebook in the stored form (module docstring); ``executed`` is not changed."""
    nb = copy.deepcopy(executed)
    nb.metadata = copy.deepcopy(original.metadata)
    nb.metadata.pop("widgets", None)
    for cell in nb.cells:
        cell.metadata.pop("execution", None)
        if cell.cell_type != "code":
            continue
        merged = []
        for out in cell.outputs:
            if "data" in out:
                out.data.pop(WIDGET_VIEW, None)
            last = merged[-1] if merged else None
            if (out.output_type == "stream" and last is not None and last.output_type == "stream"
                    and last.name == out.name):
                last.text += out.text                    # one flush later, the same stream
            else:
                merged.append(out)
        cell.outputs = merged
    return nb


def stored_text(nb: nbformat.NotebookNode) -> str:
    """The file's bytes, as text: ``nbformat.writes`` plus the final newline the files have."""
    return nbformat.writes(nb) + "\n"


def changed_cells(old: nbformat.NotebookNode, new: nbformat.NotebookNode) -> list[str]:
    """Ids of the code cells whose stored outputs differ between two notebooks of the same cells."""
    return [n.get("id", str(i)) for i, (o, n) in enumerate(zip(old.cells, new.cells))
            if n.cell_type == "code" and o.get("outputs") != n.get("outputs")]


def find(which: str) -> Path:
    """A notebook of ``notebooks/`` by its two-digit number or its file name."""
    stem = Path(which).name[:2]
    hits = sorted(NOTEBOOKS.glob(f"{stem}_*.ipynb"))
    if not hits:
        raise SystemExit(f"no notebook {which!r} in {NOTEBOOKS} (expected a number such as 05, or a file name)")
    return hits[0]


def refresh(path: Path, timeout: int = 900, execute: bool = True) -> list[str]:
    """Execute one notebook (unless ``execute`` is False) and store it in the stored form;
    returns the ids of the code cells whose outputs changed. Raises (and writes nothing) when a
    cell fails."""
    original = nbformat.read(path, as_version=4)
    executed = copy.deepcopy(original)
    if execute:
        SlicedWaitClient(executed, timeout=timeout, kernel_name="python3",
                         resources={"metadata": {"path": str(path.parent)}}).execute()
    new = normalise(executed, original)
    atomic_write_bytes(path, stored_text(new).encode("utf-8"))   # temp file + rename, the usual file mode
    return changed_cells(original, new)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("notebooks", nargs="*", help="numbers (05) or file names; default: every notebook")
    ap.add_argument("--timeout", type=int, default=900, help="seconds a cell may run (default 900)")
    ap.add_argument("--no-execute", action="store_true", help="do not run the cells; only write the stored form")
    args = ap.parse_args(argv)
    paths = [find(w) for w in args.notebooks] or sorted(NOTEBOOKS.glob("[0-9][0-9]_*.ipynb"))
    failed = []
    for path in paths:
        t0 = time.perf_counter()
        try:
            changed = refresh(path, timeout=args.timeout, execute=not args.no_execute)
        except CellExecutionError as exc:
            failed.append(path.name)
            print(f"{path.name}: a cell failed, file left as it was:\n{exc}", file=sys.stderr)
            continue
        print(f"{path.name}: {time.perf_counter() - t0:.0f} s, outputs changed in {len(changed)} code cells"
              + (f" ({', '.join(changed)})" if changed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
