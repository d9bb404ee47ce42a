"""``python -m ocsop_lite inspect``: the figures it prints and its error paths (no tracebacks)."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np

from ocsop_lite import geometry
from ocsop_lite.cli import main
from ocsop_lite.data import kitti_object as ko
from ocsop_lite.data import semantic_kitti as sk

from conftest import tiny_calib


def _json(capsys, argv):
    assert main(argv) == 0
    out = capsys.readouterr().out
    return json.loads(out)                                  # exactly one JSON object


def _error(capsys, argv) -> str:
    assert main(argv) == 2
    cap = capsys.readouterr()
    assert cap.err.startswith("error: ") and "Traceback" not in cap.err and cap.out == ""
    return cap.err


def test_semantic_kitti_json(tiny_root, capsys):
    info = _json(capsys, ["inspect", "--root", str(tiny_root), "--sequence", "08", "--frame", "000000", "--json"])
    assert info["image_size"] == [1241, 376]
    assert info["occupied"] == 40 * 60 * 2 + 10 * 10 * 8 and info["invalid"] == 56 * 256 * 32
    assert info["occluded"] == 0 and info["velodyne_points"] is None and info["depth_png"] is True
    c = tiny_calib()
    assert info["fov_voxels"] == int(geometry.fov_mask(c["Tr"], c["P2"][:3, :3]).sum()) > 0
    cc = info["class_counts"]
    assert cc["car"] == 800 and cc["road"] == 40 * 60 * 2 and cc["unknown"] == 0
    assert sum(cc.values()) == 256 * 256 * 32
    assert len(info["objects"]) == 1 and info["objects"][0]["type"] == "Car"
    assert np.allclose(info["objects"][0]["center"], [9.27, 0.0, -0.85]) and info["objects"][0]["points_inside"] is None
    # readable summary without --json
    assert main(["inspect", "--root", str(tiny_root), "--sequence", "08", "--frame", "000000"]) == 0
    text = capsys.readouterr().out
    assert "image_size       1241 x 376" in text and "car" in text and not text.lstrip().startswith("{")


def test_kitti_object_points_inside(tiny_object_root, capsys):
    c = tiny_calib()
    box = geometry.camera_box_to_lidar([2.0, 1.6, 15.0], [1.7, 0.6, 1.8], 0.5, c["Tr"])[0]
    rng = np.random.default_rng(0)
    pts = np.concatenate([box[:3] + rng.uniform(-1.5, 1.5, (400, 3)), rng.random((400, 1))], axis=1).astype(np.float32)
    sk.write_velodyne(ko.object_paths(tiny_object_root, "000000")["velodyne"], pts)
    info = _json(capsys, ["inspect", "--kitti-object", str(tiny_object_root), "--frame", "000000", "--json"])
    (obj,) = info["objects"]
    assert obj["type"] == "Cyclist" and np.allclose(obj["center"], box[:3], atol=1e-4)
    assert np.allclose(obj["size"], [1.8, 0.6, 1.7]) and math.isclose(obj["yaw"], geometry.wrap_angle(-0.5 - np.pi / 2), abs_tol=1e-4)
    x, y, z, l, w, h, yaw = box
    n = 0
    for p in pts.astype(np.float64):                        # a slow count in the box frame
        dx, dy = p[0] - x, p[1] - y
        a, b = dx * math.cos(yaw) + dy * math.sin(yaw), -dx * math.sin(yaw) + dy * math.cos(yaw)
        n += abs(a) <= l / 2 and abs(b) <= w / 2 and abs(p[2] - z) <= h / 2
    assert obj["points_inside"] == n > 0
    info1 = _json(capsys, ["inspect", "--kitti-object", str(tiny_object_root), "--frame", "000001", "--json"])
    assert info1["objects"][0]["points_inside"] is None and info1["velodyne_points"] is None


def test_error_paths(tiny_root, tiny_object_root, capsys):
    sk_args = ["inspect", "--root", str(tiny_root), "--sequence", "08", "--frame", "000000", "--json"]
    p = sk.frame_paths(tiny_root, "08", "000000")
    good = {k: p[k].read_bytes() for k in ("bin", "label", "calib", "image")}
    p["bin"].write_bytes(good["bin"][:-1])
    assert "000000.bin: 262143 bytes, expected 262144" in _error(capsys, sk_args)
    p["bin"].write_bytes(good["bin"])
    p["label"].write_bytes(good["label"][:1000])
    assert "000000.label: 1000 bytes, expected 4194304" in _error(capsys, sk_args)
    p["label"].write_bytes(good["label"])
    p["calib"].write_text("\n".join(l for l in good["calib"].decode().splitlines() if not l.startswith("Tr")))
    assert "calib.txt: missing Tr" in _error(capsys, sk_args)
    p["calib"].write_bytes(good["calib"])
    sk.write_image(p["image"], np.zeros((376, 1000, 3), np.uint8))
    assert "000000.png: image of 1000x376 is smaller than the 1220x370" in _error(capsys, sk_args)
    p["image"].write_bytes(b"\x89PNG broken")
    assert "000000.png: not a readable image" in _error(capsys, sk_args)
    p["image"].unlink()
    assert "000000.png: image not found" in _error(capsys, sk_args)
    assert "--root needs --sequence" in _error(capsys, ["inspect", "--root", str(tiny_root), "--frame", "000000"])

    ko_args = ["inspect", "--kitti-object", str(tiny_object_root), "--frame", "000000", "--json"]
    lp = ko.object_paths(tiny_object_root, "000000")["label_2"]
    lp.write_text(lp.read_text() + "Car 0.00 0 1.0 1 2 3 4 1.5 1.6 4.0 1 2\n")
    assert "000000.txt: line 2: 13 fields, expected 15" in _error(capsys, ko_args)
    cp = ko.object_paths(tiny_object_root, "000001")["calib"]
    cp.write_text("\n".join(l for l in cp.read_text().splitlines() if not l.startswith("P2")))
    assert "missing P2" in _error(capsys, ["inspect", "--kitti-object", str(tiny_object_root), "--frame", "000001"])


def test_cli_subprocess_no_traceback(tiny_root):
    r = subprocess.run([sys.executable, "-m", "ocsop_lite", "inspect", "--root", str(tiny_root), "--sequence", "08",
                        "--frame", "000009", "--json"], capture_output=True, text=True)
    assert r.returncode == 2 and r.stdout == "" and r.stderr.startswith("error: ") and "Traceback" not in r.stderr
    assert "000009.png" in r.stderr


def test_real_samples(kitti_samples, capsys):
    root = kitti_samples / "semantic_kitti"
    info = _json(capsys, ["inspect", "--root", str(root), "--sequence", "08", "--frame", "000000", "--json"])
    assert info["image_size"] == [1226, 370] and info["occupied"] == 12866 and info["invalid"] == 404690
    assert info["class_counts"] is None and info["velodyne_points"] == 123389
    c = sk.read_calib(root / "sequences" / "08" / "calib.txt")
    assert info["fov_voxels"] == int(geometry.fov_mask(c["Tr"], c["P2"][:3, :3]).sum())
    shifted = _json(capsys, ["inspect", "--root", str(root), "--sequence", "08", "--frame", "000000", "--json", "--zshift"])
    assert shifted["zshift"] and shifted["occupied"] <= info["occupied"]
    obj = _json(capsys, ["inspect", "--kitti-object", str(kitti_samples / "kitti_object"), "--frame", "000000", "--json"])
    (ped,) = obj["objects"]
    assert ped["type"] == "Pedestrian" and ped["size"] == [1.2, 0.48, 1.89] and ped["points_inside"] > 100
