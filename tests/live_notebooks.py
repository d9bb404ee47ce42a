"""The notebooks as a student uses them: JupyterLab from the pinned environment, driven in a
headless Chromium through Playwright (used by ``test_notebooks_live.py``).

nbval (``pytest``'s notebook run) executes each notebook in a bare kernel and checks stored outputs;
it never builds a widget front end, so every ``interact`` there falls back to its static picture.
This module does what a student does instead: it starts ``jupyter lab`` on a temporary copy of
``notebooks/`` + ``data_samples/`` (so running the cells never touches the repository), opens a
notebook in the browser, clicks Run > Run All Cells, waits for the kernel, moves one slider (or, in a
notebook that has none, picks another entry of a drop-down) of an ``interact`` and waits until the
figure under it is drawn again, then reads every output area of the page for errors.

We chose:
- Debian's ``/usr/bin/chromium`` driven by the ``playwright`` package from PyPI, because Playwright's
  own browser download is not reachable from this project's machines (never ``playwright install``);
- ``--LabApp.expose_app_in_browser`` so the test can ask the running JupyterLab (not the DOM's
  wording) which notebook is open, whether its kernel is idle and what each cell's execution count
  is; the cells are still run through the menu, as a student runs them;
- JupyterLab's notebook ``windowingMode`` set to ``none`` (in a temporary settings folder), so every
  cell stays in the page and the error scan sees all of them, not only those on screen.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
STDERR = '.jp-RenderedText[data-mime-type="application/vnd.jupyter.stderr"]'   # tracebacks and stderr
# a call of the notebooks' widget helper or of ipywidgets' interact (not the helper's definition)
WIDGET_CALL = re.compile(r"(?<!def )\b(?:show_widget|interact)\s*\(")


def missing_tools() -> str | None:
    """Why the live test cannot run here (None when it can)."""
    if not CHROMIUM.is_file():
        return f"{CHROMIUM} not found (Debian's chromium package; .ci/run installs it)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright Python package is not installed (pinned in environment.txt)"
    return None


def code_sources(nb_path: Path) -> list[str]:
    """The source of every code cell of a notebook (as saved on disk)."""
    try:
        nb = json.loads(Path(nb_path).read_text())
        return ["".join(c["source"]) if isinstance(c["source"], list) else c["source"]
                for c in nb["cells"] if c["cell_type"] == "code"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{nb_path}: not a readable notebook ({exc})") from exc


def is_interactive(nb_path: Path) -> bool:
    """True when a code cell calls ``show_widget(...)`` or ``interact(...)``."""
    return any(WIDGET_CALL.search(s) for s in code_sources(nb_path))


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _write_lab_settings(settings_dir: Path) -> None:
    """User settings for this run only: every cell in the DOM, no news / update / PyPI look-ups."""
    settings = {
        "@jupyterlab/notebook-extension/tracker.jupyterlab-settings": {"windowingMode": "none"},
        "@jupyterlab/apputils-extension/notification.jupyterlab-settings":
            {"fetchNews": "false", "checkForUpdates": False},
        "@jupyterlab/extensionmanager-extension/plugin.jupyterlab-settings": {"enabled": False},
    }
    for rel, value in settings.items():
        p = settings_dir / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(value))


@dataclass
class Lab:
    url: str            # http://127.0.0.1:PORT
    token: str
    root: Path          # the server's root folder (the temporary copy)
    log: Path           # the server's stdout + stderr
    proc: subprocess.Popen = field(repr=False)

    def api(self, path: str, method: str = "GET"):
        req = urllib.request.Request(f"{self.url}{path}", method=method,
                                     headers={"Authorization": f"token {self.token}"})
        with urllib.request.urlopen(req, timeout=10) as r:
            body = r.read()
        return json.loads(body) if body else None

    def log_tail(self, n: int = 40) -> str:
        with contextlib.suppress(OSError):
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        return "(no server log)"


def copy_course(repo: Path, dest: Path) -> Path:
    """``dest/notebooks`` + ``dest/data_samples``: what the server serves and the kernels read/write."""
    shutil.copytree(repo / "notebooks", dest / "notebooks",
                    ignore=shutil.ignore_patterns(".ipynb_checkpoints", "__pycache__"))
    shutil.copytree(repo / "data_samples", dest / "data_samples")
    return dest


@contextlib.contextmanager
def jupyterlab(root: Path, work: Path, start_timeout: float = 120.0):
    """Run ``jupyter lab`` on ``root`` (random free port, a token, no browser) until the block ends."""
    import secrets

    token = secrets.token_hex(24)
    port = free_port()
    for d in ("settings", "workspaces", "config", "data", "runtime"):
        (work / d).mkdir(parents=True, exist_ok=True)
    _write_lab_settings(work / "settings")
    env = dict(os.environ,
               JUPYTERLAB_SETTINGS_DIR=str(work / "settings"),
               JUPYTERLAB_WORKSPACES_DIR=str(work / "workspaces"),
               JUPYTER_CONFIG_DIR=str(work / "config"),        # no user-level jupyter config
               JUPYTER_DATA_DIR=str(work / "data"),            # signing key etc. not in ~
               JUPYTER_RUNTIME_DIR=str(work / "runtime"),
               JUPYTER_PLATFORM_DIRS="1",
               OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "2"))
    cmd = [sys.executable, "-m", "jupyterlab", "--allow-root", "--no-browser",
           "--ServerApp.open_browser=False", "--ServerApp.ip=127.0.0.1", f"--ServerApp.port={port}",
           "--ServerApp.port_retries=0", f"--IdentityProvider.token={token}",
           f"--ServerApp.root_dir={root}", "--LabApp.expose_app_in_browser=True"]
    log = work / "jupyterlab.log"
    with open(log, "wb") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                cwd=root, env=env, start_new_session=True)
    lab = Lab(f"http://127.0.0.1:{port}", token, root, log, proc)
    try:
        deadline = time.monotonic() + start_timeout
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"jupyter lab exited with {proc.returncode} before answering:\n{lab.log_tail()}")
            try:
                lab.api("/api/status")
                break
            except (urllib.error.URLError, ConnectionError, OSError):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"jupyter lab did not answer on {lab.url} within {start_timeout:.0f} s:\n"
                                       f"{lab.log_tail()}") from None
                time.sleep(0.5)
        yield lab
    finally:
        stop(proc)


def stop(proc: subprocess.Popen, grace: float = 20.0) -> None:
    """SIGTERM the server (it shuts its kernels down), then SIGKILL its process group if needed."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(grace)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)     # our own session: the server and any kernel left over
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(5)


@contextlib.contextmanager
def chromium(viewport=(1280, 860)):
    """One headless Chromium (Debian's) with a fresh profile, as a Playwright persistent context."""
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="ocsop-chromium-")
    try:
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                profile, executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_FLAGS,
                viewport={"width": viewport[0], "height": viewport[1]})
            try:
                yield ctx
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


# --- JavaScript run in the page (window.jupyterapp is exposed by --LabApp.expose_app_in_browser) ---

_JS_PANEL = """(path) => {
  const app = window.jupyterapp;
  if (!app || !app.shell) return null;
  for (const w of app.shell.widgets('main')) {
    if (w.context && w.context.path === path && w.content && w.sessionContext) return w;
  }
  return null;
}"""

JS_KERNEL_READY = f"""(path) => {{
  const w = ({_JS_PANEL})(path);
  const k = w && w.sessionContext.session && w.sessionContext.session.kernel;
  return !!(w && w.context.isReady && k && k.connectionStatus === 'connected' && k.status === 'idle');
}}"""

JS_STATE = f"""(path) => {{
  const w = ({_JS_PANEL})(path);
  if (!w) return null;
  const k = w.sessionContext.session && w.sessionContext.session.kernel;
  const cells = [];
  const model = w.content.model;
  for (let i = 0; i < model.cells.length; i++) {{
    const c = model.cells.get(i);
    if (c.type !== 'code') continue;
    cells.push({{index: i, count: c.executionCount, empty: c.sharedModel.getSource().trim() === ''}});
  }}
  const prompts = [...w.content.node.querySelectorAll('.jp-InputArea-prompt')].map(e => e.textContent);
  return {{kernel: k ? k.status : 'none', busy_prompts: prompts.filter(t => t.includes('*')).length,
           ran: window.__ocsopExecuted || 0, cells: cells}};
}}"""

# counts the kernel's execute_input messages: how many cells this kernel really executed
JS_COUNT_EXECUTIONS = f"""(path) => {{
  const w = ({_JS_PANEL})(path);
  const k = w.sessionContext.session.kernel;
  window.__ocsopExecuted = 0;
  k.iopubMessage.connect((_, msg) => {{
    if (msg.header.msg_type === 'execute_input') window.__ocsopExecuted += 1;
  }});
  return true;
}}"""

JS_ERRORS = f"""(path) => {{
  const w = ({_JS_PANEL})(path);
  if (!w) return ['the notebook panel is gone'];
  return [...w.content.node.querySelectorAll('{STDERR}')].map(e => {{
    const cell = e.closest('.jp-Cell');
    const cells = [...w.content.node.querySelectorAll('.jp-Cell')];
    return `cell ${{cells.indexOf(cell)}}: ` + e.textContent.slice(-1500);
  }});
}}"""

JS_SHUTDOWN = f"""async (path) => {{
  const w = ({_JS_PANEL})(path);
  if (w) {{ await w.sessionContext.shutdown(); }}
  return true;
}}"""


@dataclass
class Outcome:
    name: str
    seconds_run_all: float = 0.0
    seconds_widget: float = 0.0
    code_cells: int = 0
    widget: str = ""               # what was moved: "slider 'positive r' 1.00 -> 2.30" etc.
    errors: list = field(default_factory=list)
    png: bytes = b""


def _wait(page, js, arg, ok, timeout_s: float, what: str, poll_s: float = 0.5):
    """Evaluate ``js(arg)`` until ``ok(value)``; raise TimeoutError naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = page.evaluate(js, arg)
        if ok(value):
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: not done after {timeout_s:.0f} s (last state: {str(value)[:600]})")
        time.sleep(poll_s)


def _run_all(page, path: str, timeout_s: float) -> dict:
    """Run > Run All Cells from the menu bar; return the state once no cell is queued or running."""
    page.evaluate(JS_COUNT_EXECUTIONS, path)
    page.locator("#jp-MainMenu .lm-MenuBar-itemLabel", has_text=re.compile(r"^Run$")).click()
    page.locator(".lm-Menu-itemLabel:visible", has_text=re.compile(r"^Run All Cells$")).click()
    # the click queues every cell ([*]) at once; wait for that, then for the queue to drain
    _wait(page, JS_STATE, path, lambda s: s and (s["busy_prompts"] > 0 or s["kernel"] != "idle" or s["ran"] > 0),
          30, f"{path}: Run All Cells did not start")
    settled = 0
    deadline = time.monotonic() + timeout_s
    while True:
        s = page.evaluate(JS_STATE, path)
        if s and s["busy_prompts"] == 0 and s["kernel"] == "idle":
            settled += 1
            if settled >= 3:                 # idle three polls in a row, nothing queued
                return s
        else:
            settled = 0
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path}: cells still running after {timeout_s:.0f} s (state: {str(s)[:600]})")
        time.sleep(0.5)


def _widget_image(interact) -> str | None:
    """The src of the (last) image the interact's output area shows, None if it shows none.
    One query inside the page: counting the images and then reading the last one's src in two
    calls races with the callback, which clears the output area in between (the second call
    then waited out Playwright's 30 s for an image that was gone: a flaky failure of
    test_live_check_catches_a_failing_callback, whose callback raises)."""
    return interact.evaluate(
        "e => { const i = e.querySelectorAll('.widget-output img');"
        " return i.length ? i[i.length - 1].getAttribute('src') : null; }")


def _move_one_widget(page, path: str, timeout_s: float):
    """Move the first slider of an interact (or pick another drop-down entry when the notebook's
    interacts have no slider); wait until the figure under it is drawn again.
    Returns (what it did, the interact's locator)."""
    interacts = page.locator(".jp-Notebook .widget-interact")
    if interacts.count() == 0:
        body = page.locator(".jp-Notebook").inner_text()
        hint = " (the notebook printed 'widgets unavailable')" if "widgets unavailable" in body else ""
        raise AssertionError(f"{path}: calls show_widget/interact but no interact widget rendered in JupyterLab{hint}")
    target = kind = None
    for i in range(interacts.count()):
        it = interacts.nth(i)
        if it.locator(".widget-slider .noUi-handle").count():
            target, kind = it, "slider"
            break
    if target is None:
        for i in range(interacts.count()):
            it = interacts.nth(i)
            if it.locator(".widget-dropdown select").count():
                target, kind = it, "dropdown"
                break
    if target is None:
        raise AssertionError(f"{path}: an interact rendered but it has neither a slider nor a drop-down to move")
    target.scroll_into_view_if_needed()
    deadline = time.monotonic() + 60
    while (before := _widget_image(target)) is None:
        if time.monotonic() > deadline:
            raise AssertionError(f"{path}: the interact shows no figure before it is moved")
        time.sleep(0.5)

    if kind == "slider":
        slider = target.locator(".widget-slider").first
        label = slider.locator(".widget-label").first.inner_text().strip()
        readout = slider.locator(".widget-readout").first
        old = readout.inner_text().strip()
        handle = slider.locator(".noUi-handle").first
        track = slider.locator(".noUi-base").first
        hb, tb = handle.bounding_box(), track.bounding_box()
        x0, y0 = hb["x"] + hb["width"] / 2, hb["y"] + hb["height"] / 2
        frac = 0.8 if (x0 - tb["x"]) < tb["width"] / 2 else 0.2     # drag well away from where it is
        page.mouse.move(x0, y0)
        page.mouse.down()
        page.mouse.move(tb["x"] + frac * tb["width"], y0, steps=8)
        page.mouse.up()
        new = readout.inner_text().strip()
        if new == old:
            raise AssertionError(f"{path}: dragging slider {label!r} left its value at {old}")
        did = f"slider {label!r} {old} -> {new}"
    else:
        select = target.locator(".widget-dropdown select").first
        label = target.locator(".widget-dropdown .widget-label").first.inner_text().strip()
        options = select.locator("option").all_inner_texts()
        if len(options) < 2:
            raise AssertionError(f"{path}: drop-down {label!r} has a single entry, nothing to move")
        old = select.evaluate("s => s.options[s.selectedIndex].text")
        new = next(o for o in options if o != old)
        select.select_option(label=new)
        did = f"drop-down {label!r} {old!r} -> {new!r}".replace("\xa0", " ")   # ipywidgets shows spaces as nbsp

    page.mouse.move(2, 2)
    deadline = time.monotonic() + timeout_s
    while True:
        after = _widget_image(target)
        s = page.evaluate(JS_STATE, path)
        errors_in_widget = target.locator(STDERR).count()
        if errors_in_widget or (after is not None and after != before and s and s["kernel"] == "idle"):
            break
        if time.monotonic() > deadline:
            raise AssertionError(f"{path}: after {did} the figure was not drawn again within {timeout_s:.0f} s")
        time.sleep(0.5)
    # let every update the drag queued finish (continuous_update sends several)
    _wait(page, JS_STATE, path, lambda s: s and s["kernel"] == "idle" and s["busy_prompts"] == 0, timeout_s,
          f"{path}: kernel busy after {did}")
    time.sleep(1.0)
    return did, target


def _screenshot(page, path: str, focus) -> bytes:
    """The viewport with ``focus`` (the moved interact's cell, else the last figure) at the top."""
    page.evaluate("() => window.jupyterapp.shell.collapseLeft()")
    if focus is not None:
        focus.evaluate("e => (e.closest('.jp-Cell') || e).scrollIntoView({block: 'start'})")
    time.sleep(1.0)
    return page.screenshot(type="png")


def drive(ctx, lab: Lab, nb_rel: str, *, run_timeout_s: float = 300.0, widget_timeout_s: float = 120.0,
          interactive: bool) -> Outcome:
    """Open ``nb_rel`` (relative to the server root) in a new tab, run all cells, move one widget when
    ``interactive``, collect error outputs and a screenshot; the kernel is shut down at the end.
    A failure (time-out, no widget, a figure not redrawn) is recorded in ``errors``, not raised, so
    the screenshot of the failing page comes back too."""
    out = Outcome(name=nb_rel)
    page = ctx.new_page()
    try:
        page.goto(f"{lab.url}/lab/tree/{nb_rel}?reset&token={lab.token}", wait_until="domcontentloaded",
                  timeout=120_000)
        # a kernel-picker dialog would only come from a notebook without kernelspec metadata
        _wait(page, JS_KERNEL_READY, nb_rel, bool, 180, f"{nb_rel}: notebook open with an idle kernel", 1.0)
        t = time.monotonic()
        state = _run_all(page, nb_rel, run_timeout_s)
        out.seconds_run_all = time.monotonic() - t
        cells = [c for c in state["cells"] if not c["empty"]]
        out.code_cells = len(cells)
        out.errors = page.evaluate(JS_ERRORS, nb_rel)
        not_run = [c["index"] for c in cells if c["count"] is None]
        if not_run:
            out.errors.append(f"cells {not_run} never ran (Run All stops at the first error)")
        counts = [c["count"] for c in cells if c["count"] is not None]
        if counts != list(range(1, len(counts) + 1)):
            out.errors.append(f"execution counts {counts} are not 1..{len(counts)} in a fresh kernel")
        if not out.errors and state["ran"] != len(cells):
            out.errors.append(f"the kernel executed {state['ran']} cells, the notebook has {len(cells)} non-empty code cells")
        focus = None
        if interactive and not out.errors:
            t = time.monotonic()
            out.widget, focus = _move_one_widget(page, nb_rel, widget_timeout_s)
            out.seconds_widget = time.monotonic() - t
            out.errors += page.evaluate(JS_ERRORS, nb_rel)
        elif not interactive:
            imgs = page.locator(".jp-Notebook .jp-OutputArea-output img")
            focus = imgs.nth(imgs.count() - 1) if imgs.count() else None
        if out.errors and page.locator(f".jp-Notebook {STDERR}").count():
            focus = page.locator(f".jp-Notebook {STDERR}").first        # show the first traceback
        out.png = _screenshot(page, nb_rel, focus)
        return out
    except Exception as exc:                  # Playwright errors, time-outs, assertion failures
        out.errors.append(f"{type(exc).__name__}: {exc}")
        with contextlib.suppress(Exception):
            out.errors += page.evaluate(JS_ERRORS, nb_rel)
        with contextlib.suppress(Exception):
            page.locator(f".jp-Notebook {STDERR}").first.evaluate(
                "e => (e.closest('.jp-Cell') || e).scrollIntoView({block: 'start'})", timeout=2000)
        with contextlib.suppress(Exception):
            out.png = page.screenshot(type="png")
        out.errors = list(dict.fromkeys(out.errors))
        return out
    finally:
        with contextlib.suppress(Exception):
            page.evaluate(JS_SHUTDOWN, nb_rel)
        with contextlib.suppress(Exception):
            page.close()
