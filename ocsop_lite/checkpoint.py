"""Checkpoints: save, load, check against a config, export the slim weights that ship.

A checkpoint holds the weights, the optimiser state, the config (``Config.to_dict()``), the
setting, the stage, the step, the RNG states and the loss history; every write is atomic
(temp + rename). Loading a structurally different config names the differing fields.

A checkpoint is untrusted input: loading it never runs code. We chose torch's own
``weights_only=True`` loader over safetensors + JSON, because a checkpoint that resumes
training holds the optimiser state (nested dicts and lists of tensors and numbers), which
that loader reads as it is, with no new dependency and one file per checkpoint; the RNG
states, which numpy and Python give as objects, are stored as tensors and plain numbers
(``rng_state``). Files of the older format (pickled numpy RNG state) are refused with the
command that converts a trusted one (``convert_legacy``, CLI ``convert-checkpoint --trust``).
"""
from __future__ import annotations

import pickle
import random
import re
from pathlib import Path

import numpy as np
import torch

from .config import Config, config_from_dict
from .errors import UserError
from .io_utils import atomic_save_torch
from .runtime import unwrap


class CheckpointError(UserError):
    """A checkpoint file is missing, unreadable, not ours, or does not fit the model."""


FORMAT = "ocsop-lite-checkpoint-2"
LEGACY_FORMATS = ("ocsop-lite-checkpoint-1",)
REQUIRED = {"format": str, "model": dict, "config": dict, "setting": str, "stage": int}


def convert_hint(path) -> str:
    return (f"if you trust the file's origin, convert it once with "
            f"`python -m ocsop_lite convert-checkpoint --trust {path} NEW.pt` (that runs its pickle code)")


# --------------------------------------------------------------------------- RNG states as plain data
def rng_state() -> dict:
    """torch, numpy and Python RNG states as tensors and plain numbers (loadable with weights_only)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, py_state, py_gauss = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": {"kind": str(kind), "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "gauss": float(gauss)},
            "python": {"version": int(version), "state": torch.tensor(py_state, dtype=torch.int64),
                       "gauss": py_gauss}}


def restore_rng(state: dict) -> None:
    """Inverse of ``rng_state``."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["state"].tolist()), p["gauss"]))


# --------------------------------------------------------------------------- save / load
def save_checkpoint(path, *, model, optimizer, cfg: Config, setting: str, stage: int, step: int,
                    done: bool, history: list, extra: dict | None = None) -> None:
    """Write a checkpoint atomically. Everything in it is a tensor or plain data (str, int,
    float, bool, None, lists, dicts), so ``load_checkpoint`` reads it without running code."""
    core = unwrap(model)
    state = {
        "format": FORMAT,
        "model": core.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "config": cfg.to_dict(),
        "setting": setting,
        "stage": stage,
        "step": step,
        "done": done,
        "history": history,
        "rng": rng_state(),
    }
    if extra:
        state.update(extra)
    atomic_save_torch(state, path)


def _check_contents(path, ck) -> dict:
    if not isinstance(ck, dict):
        raise CheckpointError(f"{path}: not an ocsop-lite checkpoint (holds a {type(ck).__name__}, expected a dict)")
    fmt = ck.get("format")
    if fmt in LEGACY_FORMATS:
        raise CheckpointError(f"{path}: old checkpoint format {fmt!r}, refused; " + convert_hint(path))
    if fmt != FORMAT:
        raise CheckpointError(f"{path}: not an ocsop-lite checkpoint (format tag {fmt!r}, expected {FORMAT!r})")
    for key, kind in REQUIRED.items():
        if not isinstance(ck.get(key), kind):
            raise CheckpointError(f"{path}: checkpoint field {key!r} is missing or not a {kind.__name__}")
    from .config import SETTINGS

    if ck["setting"] not in SETTINGS or ck["stage"] not in (1, 2, 3):
        raise CheckpointError(f"{path}: checkpoint names setting {ck['setting']!r} / stage {ck['stage']!r} "
                              f"(expected one of {SETTINGS} / 1-3)")
    bad = [k for k, v in ck["model"].items() if not (isinstance(k, str) and torch.is_tensor(v))]
    if bad:
        raise CheckpointError(f"{path}: checkpoint weights hold non-tensor entries (e.g. {bad[0]!r})")
    return ck


def load_checkpoint(path, map_location="cpu") -> dict:
    """Read a checkpoint without executing code from it.

    ``torch.load(weights_only=True)``: the unpickler builds tensors and plain containers only
    and refuses any other object (a crafted pickle that would call ``os.system`` fails here,
    before anything runs). Then the contents are checked (format tag, required fields and
    types, known setting and stage, tensor weights). Every failure is one ``CheckpointError``
    line naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        blocked = re.search(r"GLOBAL (\S+)", str(e))
        if blocked:                                        # a pickled object the safe loader will not build
            raise CheckpointError(f"{path}: refused, loading it would have to run code named in its pickle "
                                  f"({blocked.group(1)}); " + convert_hint(path)) from None
        raise CheckpointError(f"{path}: not a readable checkpoint (not a torch checkpoint file)") from None
    except Exception as e:  # truncated zip, not a torch file, ...
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(e).__name__}: {msg[:120]})") from None
    return _check_contents(path, ck)


def convert_legacy(src, dst) -> int:
    """Rewrite a TRUSTED older checkpoint in the current, code-free format. Returns bytes written.

    This is the one place a checkpoint is unpickled with ``weights_only=False``, i.e. by running
    whatever code its pickle names: only for files whose origin you trust (the CLI asks for
    ``--trust``). Numpy / Python RNG states become tensors and plain numbers.
    """
    src = Path(src)
    if not src.is_file():
        raise CheckpointError(f"{src}: checkpoint not found")
    try:
        ck = torch.load(src, map_location="cpu", weights_only=False)
    except Exception as e:
        raise CheckpointError(f"{src}: not a readable checkpoint ({type(e).__name__}: {str(e)[:160]})") from None
    if not isinstance(ck, dict) or ck.get("format") not in (*LEGACY_FORMATS, FORMAT):
        raise CheckpointError(f"{src}: not an ocsop-lite checkpoint (format tag {getattr(ck, 'get', lambda k: None)('format')!r})")
    out = dict(ck)
    out["format"] = FORMAT
    rng = ck.get("rng")
    if isinstance(rng, dict) and isinstance(rng.get("numpy"), tuple):
        kind, keys, pos, has_gauss, gauss = rng["numpy"]
        version, py_state, py_gauss = rng["python"]
        out["rng"] = {"torch": rng["torch"],
                      "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys).astype(np.int64)),
                                "pos": int(pos), "has_gauss": int(has_gauss), "gauss": float(gauss)},
                      "python": {"version": int(version), "state": torch.tensor(py_state, dtype=torch.int64),
                                 "gauss": py_gauss}}
    if "exported_from" in out:
        out["exported_from"] = Path(str(out["exported_from"])).name
    _check_contents(dst, out)
    atomic_save_torch(out, dst)
    load_checkpoint(dst)                                   # the result loads safely
    return Path(dst).stat().st_size


def config_mismatch(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted names of config fields that differ between two ``Config.to_dict()`` dicts."""
    diffs = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, "<missing>"), b.get(k, "<missing>")
        if isinstance(va, dict) and isinstance(vb, dict):
            diffs += config_mismatch(va, vb, f"{prefix}{k}.")
        elif (list(va) if isinstance(va, (list, tuple)) else va) != (list(vb) if isinstance(vb, (list, tuple)) else vb):
            diffs.append(f"{prefix}{k}: checkpoint {va!r} vs model {vb!r}")
    return diffs


# Fields that change the network's structure; the others (training budget, loss weights,
# thresholds) may differ between a checkpoint and the model it is loaded into.
STRUCTURAL = ("grid", "image", "edd", "unet", "det.classes", "det.bev_channels", "det.bev_layers",
              "det.mlp_hidden", "det.bev_pool", "fusion.dim", "fusion.heads", "fusion.points")
# ... and the modules they shape: a checkpoint without those modules (stage 1 of setting III,
# which the ablation's arms branch from) fits a model that differs in them. det.classes also
# sets the fusion's box width, so det.* count where the checkpoint has a detector or a fusion.
FIELD_MODULES = {"det.": ("detector", "fusion"), "fusion.": ("fusion",)}


def structural_mismatch(ck: dict, cfg: Config, path="checkpoint") -> list[str]:
    """The structural config fields (``STRUCTURAL``) in which checkpoint ``ck`` and ``cfg``
    differ, leaving out the fields of modules the checkpoint does not hold (``FIELD_MODULES``).
    Fields the checkpoint's config lacks (added to the package after it was written) take
    their defaults, which by this project's rule keep the older behaviour."""
    try:
        stored = config_from_dict(ck["config"]).to_dict()
    except (TypeError, KeyError, ValueError) as e:
        raise CheckpointError(f"{path}: config in checkpoint is unreadable ({e})") from None
    modules = {k.split(".")[0] for k in ck.get("model", {})}
    out = []
    for d in config_mismatch(stored, cfg.to_dict()):
        if not any(d.startswith(s) for s in STRUCTURAL):
            continue
        owners = next((m for prefix, m in FIELD_MODULES.items() if d.startswith(prefix)), None)
        if owners is None or modules & set(owners):
            out.append(d)
    return out


def load_into(model: torch.nn.Module, ck: dict, cfg: Config, path="checkpoint") -> None:
    """Load weights, failing with the list of structural config fields that differ
    (``structural_mismatch``)."""
    diffs = structural_mismatch(ck, cfg, path)
    if diffs:
        raise CheckpointError(f"{path}: checkpoint was trained with another config: " + "; ".join(diffs))
    core = unwrap(model)
    try:
        core.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the model of setting "
                            f"{getattr(core, 'setting', '?')} (checkpoint setting {ck.get('setting')}): {e}") from None


def export_weights(src, dst) -> int:
    """Copy a checkpoint without its optimiser and RNG state (what ``data_samples/`` ships).

    The result still loads with ``model_from_checkpoint``; it cannot ``--resume``. Returns
    the size in bytes.
    """
    ck = load_checkpoint(src)
    slim = {k: v for k, v in ck.items() if k not in ("optimizer", "rng")}
    slim["optimizer"], slim["exported_from"] = None, Path(src).name    # no machine path in a shipped file
    atomic_save_torch(slim, dst)
    return Path(dst).stat().st_size


def model_from_checkpoint(path, device="cpu"):
    """(model in eval mode, cfg, checkpoint dict) from a checkpoint file."""
    from .model.ocsop import build_model

    ck = load_checkpoint(path)
    try:
        cfg = config_from_dict(ck["config"])
    except (TypeError, KeyError) as e:
        raise CheckpointError(f"{path}: config in checkpoint is unreadable ({e})") from None
    model = build_model(cfg, setting=ck["setting"])
    load_into(model, ck, cfg, path)
    model.to(device).eval()
    return model, cfg, ck
