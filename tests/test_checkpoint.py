"""Checkpoints are data, not code: crafted, truncated, foreign and old-format files are refused
cleanly; RNG states round-trip as plain data; the shipped files are in the safe format."""
from __future__ import annotations

import os
import pickle
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ocsop_lite.checkpoint import (FORMAT, CheckpointError, convert_legacy, load_checkpoint, restore_rng,
                                   rng_state, save_checkpoint)
from ocsop_lite.config import get_config
from ocsop_lite.model.ocsop import build_model

REPO = Path(__file__).resolve().parents[1]


class _Payload:
    """Unpickling this runs ``os.system(cmd)``: the classic malicious-checkpoint payload."""

    def __init__(self, cmd):
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


def _evil(tmp_path) -> tuple[Path, Path]:
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    torch.save({"format": FORMAT, "model": {}, "config": {}, "setting": "I", "stage": 3,
                "x": _Payload(f"touch {marker}")}, path)
    return path, marker


def test_crafted_pickle_is_refused_and_does_not_run(tmp_path):
    path, marker = _evil(tmp_path)
    with pytest.raises(CheckpointError, match=r"evil\.pt: refused.*convert-checkpoint --trust"):
        load_checkpoint(path)
    assert not marker.exists()


def test_crafted_pickle_through_the_cli(tmp_path):
    path, marker = _evil(tmp_path)
    r = subprocess.run([sys.executable, "-m", "ocsop_lite", "predict", "--checkpoint", str(path), "--root",
                        str(tmp_path / "nowhere"), "--out", str(tmp_path / "pred")],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "evil.pt: refused" in lines[0], r.stderr
    assert not marker.exists()
    assert not (tmp_path / "pred").exists()


def test_truncated_and_foreign_files_are_refused(tmp_path):
    cfg = get_config("lite")
    good = tmp_path / "good.pt"
    save_checkpoint(good, model=build_model(cfg, "III"), optimizer=None, cfg=cfg, setting="III", stage=1,
                    step=0, done=True, history=[])
    assert load_checkpoint(good)["format"] == FORMAT
    data = good.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"trunc\.pt: not a readable checkpoint"):
        load_checkpoint(tmp_path / "trunc.pt")
    (tmp_path / "image.pt").write_bytes((REPO / "docs" / "gallery.png").read_bytes()[:4096])
    with pytest.raises(CheckpointError, match=r"image\.pt: not a readable checkpoint"):
        load_checkpoint(tmp_path / "image.pt")
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    with pytest.raises(CheckpointError, match=r"tensor\.pt: not an ocsop-lite checkpoint \(holds a Tensor"):
        load_checkpoint(tmp_path / "tensor.pt")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match=r"other\.pt: not an ocsop-lite checkpoint \(format tag"):
        load_checkpoint(tmp_path / "other.pt")
    ck = load_checkpoint(good)
    del ck["setting"]
    torch.save(ck, tmp_path / "nosetting.pt")
    with pytest.raises(CheckpointError, match=r"nosetting\.pt: checkpoint field 'setting' is missing"):
        load_checkpoint(tmp_path / "nosetting.pt")
    ck = load_checkpoint(good)
    ck["setting"] = "V"
    torch.save(ck, tmp_path / "badsetting.pt")
    with pytest.raises(CheckpointError, match=r"badsetting\.pt: checkpoint names setting 'V'"):
        load_checkpoint(tmp_path / "badsetting.pt")


def test_rng_state_round_trip_is_exact():
    torch.manual_seed(3), np.random.seed(4), random.seed(5)
    np.random.standard_normal()                      # leaves a cached Gaussian in numpy's state? (legacy API)
    st = rng_state()
    a = (torch.rand(5), np.random.rand(5), [random.random() for _ in range(5)], random.gauss(0, 1))
    torch.manual_seed(0), np.random.seed(0), random.seed(0)
    restore_rng(st)
    b = (torch.rand(5), np.random.rand(5), [random.random() for _ in range(5)], random.gauss(0, 1))
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2] and a[3] == b[3]


def test_legacy_checkpoint_is_refused_then_converted(tmp_path):
    cfg = get_config("lite")
    model = build_model(cfg, "III")
    legacy = {"format": "ocsop-lite-checkpoint-1", "model": model.state_dict(), "optimizer": None,
              "config": cfg.to_dict(), "setting": "III", "stage": 1, "step": 7, "done": True, "history": [],
              "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
              "exported_from": "/some/machine/path/stage1.pt"}
    old = tmp_path / "old.pt"
    torch.save(legacy, old)
    with pytest.raises(CheckpointError, match=r"old\.pt: .*(refused).*convert-checkpoint --trust"):
        load_checkpoint(old)
    r = subprocess.run([sys.executable, "-m", "ocsop_lite", "convert-checkpoint", str(old), str(tmp_path / "x.pt")],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and "--trust" in r.stderr and not (tmp_path / "x.pt").exists()
    convert_legacy(old, tmp_path / "new.pt")
    ck = load_checkpoint(tmp_path / "new.pt")
    assert ck["step"] == 7 and ck["exported_from"] == "stage1.pt"
    assert all(torch.equal(ck["model"][k], v) for k, v in legacy["model"].items())
    kind, keys, pos, _, _ = legacy["rng"]["numpy"]
    assert np.array_equal(ck["rng"]["numpy"]["keys"].numpy().astype(np.uint32), keys) and ck["rng"]["numpy"]["pos"] == pos


@pytest.mark.parametrize("name", ["checkpoint_I.pt", "checkpoint_III.pt"])
def test_shipped_checkpoints_are_safe_and_hold_no_machine_path(name):
    path = REPO / "data_samples" / name
    ck = load_checkpoint(path)                       # weights_only=True
    assert ck["format"] == FORMAT
    assert not _machine_paths(path), f"{name} holds a machine path: {_machine_paths(path)}"
    with pytest.raises(pickle.UnpicklingError):      # sanity: the refusing loader is really strict
        torch.load(_evil_bytes(), weights_only=True)


PATH_NEEDLES = (b"/tmp/", b"/work/", b"/home/", b"/root/", b"/Users/", b"C:\\")


def _machine_paths(path) -> list:
    """The machine-path needles found in a torch checkpoint's zip: in its member names and in every
    member but the tensor storages (``archive/data/N``), whose raw float bytes are random data that
    spell "C:\\" or "/tmp/" by chance (one shipped file's did)."""
    import zipfile

    hits = []
    with zipfile.ZipFile(path) as z:
        for n in z.namelist():
            if any(k in n.encode() for k in PATH_NEEDLES):
                hits.append(n)
            if n.split("/")[-2:-1] == ["data"] and n.split("/")[-1].isdigit():
                continue                                    # a tensor's storage: numbers, not text
            hits += [f"{n}: {k!r}" for k in PATH_NEEDLES if k in z.read(n)]
    return hits


def test_the_machine_path_check_finds_a_path_in_a_checkpoint(tmp_path):
    torch.save({"model": {"w": torch.zeros(3)}, "note": "made in /home/someone/run"}, tmp_path / "a.pt")
    torch.save({"model": {"w": torch.zeros(3)}, "note": "made here"}, tmp_path / "b.pt")
    assert _machine_paths(tmp_path / "a.pt") and not _machine_paths(tmp_path / "b.pt")


def _evil_bytes():
    import io

    buf = io.BytesIO()
    torch.save({"x": _Payload("true")}, buf)
    buf.seek(0)
    return buf
