"""pyproject.toml declares what the package imports: every third-party module imported anywhere
in ocsop_lite/ (function-local imports included) is a runtime dependency or an optional extra,
and the model files import torch and the standard library only."""
from __future__ import annotations

import ast
import re
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# import name -> distribution name
DIST = {"cv2": "opencv-python-headless", "torch": "torch", "numpy": "numpy", "matplotlib": "matplotlib",
        "tqdm": "tqdm", "pyvista": "pyvista", "ipywidgets": "ipywidgets", "shapely": "shapely",
        "threadpoolctl": "threadpoolctl"}


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def _declared() -> tuple[set[str], set[str]]:
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    name = lambda req: re.split(r"[<>=!~ ;\[]", req, maxsplit=1)[0].strip().lower()
    runtime = {name(r) for r in meta["dependencies"]}
    extras = {name(r) for reqs in meta.get("optional-dependencies", {}).values() for r in reqs}
    return runtime, extras


def test_every_third_party_import_is_declared():
    runtime, extras = _declared()
    stdlib = set(sys.stdlib_module_names)
    missing = []
    for f in sorted((REPO / "ocsop_lite").rglob("*.py")):
        for mod in _imports(f) - stdlib - {"ocsop_lite"}:
            dist = DIST.get(mod)
            if dist is None or dist not in runtime | extras:
                missing.append(f"{f.relative_to(REPO)} imports {mod} (distribution {dist}) not in pyproject.toml")
    assert not missing, "\n".join(missing)
    assert {"torch", "numpy", "opencv-python-headless", "matplotlib", "tqdm", "threadpoolctl"} <= runtime


def test_model_files_depend_on_torch_only():
    for f in sorted((REPO / "ocsop_lite" / "model").glob("*.py")):
        if f.name in ("ocsop.py", "__init__.py"):   # ocsop.py wires the modules from the config
            continue
        third = _imports(f) - set(sys.stdlib_module_names)
        assert third <= {"torch"}, f"{f.name} imports {sorted(third - {'torch'})}"
