"""Every import in ocsop_lite/ points downward (docs/package.md): a module imports only modules
of its own layer or a lower one, function-local imports included; model files never import
data/, and no library module imports commands/ or cli."""
from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "ocsop_lite"

LAYERS = {
    1: ["config", "classes", "geometry", "errors", "io_utils", "runtime", "threads", "testing"],
    2: ["model", "data"],
    3: ["training", "inference", "checkpoint", "prediction_tree", "losses", "evaluation", "detection_eval",
        "report_tables", "viz"],
    4: ["experiments", "report", "bench", "realcheck"],
    5: ["commands", "cli", "__main__", "__init__"],
}
LAYER_OF = {name: layer for layer, names in LAYERS.items() for name in names}


def _top(module: str) -> str:
    """'ocsop_lite.model.fusion' / 'model.fusion' -> 'model'."""
    parts = module.split(".")
    return parts[1] if parts[0] == "ocsop_lite" and len(parts) > 1 else parts[0]


def _targets(path: Path, text: str | None = None) -> list[str]:
    """Package-internal imports of one file (its source ``text``, read from ``path`` by default),
    as dotted names relative to ocsop_lite."""
    rel = path.relative_to(PKG).with_suffix("").parts          # e.g. ('data', 'synthetic', 'frame')
    pkg = list(rel[:-1]) if rel[-1] != "__init__" else list(rel[:-1])
    out = []
    for node in ast.walk(ast.parse(path.read_text() if text is None else text)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - (node.level - 1)] if node.level > 1 else pkg
                mod = ".".join(base + ([node.module] if node.module else []))
                names = [mod] if node.module else [".".join(base + [a.name]) for a in node.names]
                out += [n for n in names if n]
            elif node.module == "ocsop_lite":                   # from ocsop_lite import cli, commands
                out += [a.name for a in node.names]
            elif node.module and node.module.split(".")[0] == "ocsop_lite":
                out.append(".".join(node.module.split(".")[1:]))
        elif isinstance(node, ast.Import):
            out += [".".join(a.name.split(".")[1:]) for a in node.names if a.name.split(".")[0] == "ocsop_lite"]
    return [t for t in out if t]


def test_every_module_has_a_layer():
    for f in PKG.rglob("*.py"):
        top = f.relative_to(PKG).parts[0].removesuffix(".py")
        assert top in LAYER_OF, f"{f.relative_to(PKG)}: add it to a layer in docs/package.md and this test"


def test_imports_point_downward():
    bad = []
    for f in sorted(PKG.rglob("*.py")):
        here = f.relative_to(PKG).parts[0].removesuffix(".py")
        for t in _targets(f):
            there = t.split(".")[0]
            if there not in LAYER_OF:
                continue
            if LAYER_OF[there] > LAYER_OF[here]:
                bad.append(f"{f.relative_to(PKG)} (layer {LAYER_OF[here]}) imports {t} (layer {LAYER_OF[there]})")
            if here == "model" and there not in ("model",) and f.name != "ocsop.py":
                bad.append(f"{f.relative_to(PKG)} is a model file and imports {t} (model files: torch only)")
            if here == "model" and there == "data":
                bad.append(f"{f.relative_to(PKG)} imports {t}: the model never reads data")
    assert not bad, "\n".join(bad)


def test_the_checker_sees_relative_and_absolute_imports():
    assert "checkpoint" in _targets(PKG / "training.py")
    assert any(t.startswith("data.") or t == "data" for t in _targets(PKG / "experiments.py"))
    src = ("from ocsop_lite import cli, commands\nimport ocsop_lite.report\nfrom ocsop_lite.bench import run\n"
           "from . import viz\nfrom .experiments import demo\nimport numpy\nfrom torch import nn\n")
    assert _targets(PKG / "training.py", src) == ["cli", "commands", "report", "bench", "viz", "experiments"]
