"""Formats: bit-exact round trips, packbits order, bad input, and the real KITTI samples."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from ocsop_lite import classes, geometry
from ocsop_lite.data import kitti_object as ko
from ocsop_lite.data import semantic_kitti as sk
from ocsop_lite.errors import DataFormatError

from conftest import tiny_calib

DIMS = (256, 256, 32)


# --------------------------------------------------------------------------- voxels
def test_packbits_order_hand_made_byte(tmp_path):
    # voxels (0,0,0), (0,0,2) and (0,0,7) set: flat indices 0, 2, 7 -> byte 0 = 0b10100001
    m = np.zeros(DIMS, bool)
    m[0, 0, [0, 2, 7]] = True
    m[0, 1, 0] = True                 # flat index 32 -> byte 4, MSB = 0x80
    m[255, 255, 31] = True            # last voxel -> last byte, LSB = 0x01
    sk.write_bits(tmp_path / "a.bin", m)
    data = (tmp_path / "a.bin").read_bytes()
    assert len(data) == 262144
    assert data[0] == 0b10100001 and data[4] == 0x80 and data[-1] == 0x01
    assert sum(bin(b).count("1") for b in data) == 5
    back = sk.read_bits(tmp_path / "a.bin")
    assert back.dtype == bool and back.shape == DIMS and np.array_equal(back, m)


def test_bits_and_label_round_trip_bit_exact(tmp_path):
    rng = np.random.default_rng(1)
    m = rng.random(DIMS) < 0.3
    sk.write_bits(tmp_path / "x.invalid", m)
    raw_bytes = (tmp_path / "x.invalid").read_bytes()
    assert np.array_equal(sk.read_bits(tmp_path / "x.invalid"), m)
    sk.write_bits(tmp_path / "y.invalid", sk.read_bits(tmp_path / "x.invalid"))
    assert (tmp_path / "y.invalid").read_bytes() == raw_bytes

    raw = rng.choice(np.array(list(classes.RAW_TO_LEARNING), np.uint16), size=DIMS)
    raw[0, 0, 0] = 65535
    sk.write_label(tmp_path / "x.label", raw)
    data = (tmp_path / "x.label").read_bytes()
    assert len(data) == 256 * 256 * 32 * 2
    assert data[:2] == raw[0, 0, 0].astype("<u2").tobytes()             # little-endian, C order
    assert data[2:4] == raw[0, 0, 1].astype("<u2").tobytes()             # z fastest
    back = sk.read_label(tmp_path / "x.label")
    assert back.dtype == np.uint16 and np.array_equal(back, raw)


def test_zshift_is_explicit(tmp_path):
    m = np.zeros(DIMS, bool)
    m[3, 4, 5] = True
    m[3, 4, 0] = True                 # moves into the previous column (3, 3, 31)
    sk.write_bits(tmp_path / "a.bin", m)
    assert np.array_equal(sk.read_bits(tmp_path / "a.bin"), m)          # default: data untouched
    fixed = sk.read_bits(tmp_path / "a.bin", zshift=True)
    assert fixed[3, 4, 4] and fixed[3, 3, 31] and fixed.sum() == 2       # true[k] = stored[k + 1]


@pytest.mark.parametrize("suffix,size", [("label", 4194304), ("bin", 262144), ("invalid", 262144)])
def test_wrong_sized_voxel_files(tmp_path, suffix, size):
    read = sk.read_label if suffix == "label" else sk.read_bits
    for n in (size - 1, size + 2, 0):
        f = tmp_path / f"000000.{suffix}"
        f.write_bytes(b"\0" * n)
        with pytest.raises(DataFormatError, match=rf"000000\.{suffix}.*{n} bytes, expected {size}"):
            read(f)
    with pytest.raises(DataFormatError, match="not found"):
        read(tmp_path / f"missing.{suffix}")


def test_writers_refuse_bad_arrays_and_leave_nothing(tmp_path):
    with pytest.raises(ValueError, match="shape"):
        sk.write_bits(tmp_path / "a.bin", np.zeros((64, 64, 8), bool))
    with pytest.raises(ValueError, match="uint16"):
        sk.write_label(tmp_path / "a.label", np.full(DIMS, 70000, np.int64))
    with pytest.raises(ValueError, match="0-1"):
        sk.write_bits(tmp_path / "a.bin", np.full(DIMS, 2, np.uint8))
    assert list(tmp_path.iterdir()) == []                             # no temp file left behind


# --------------------------------------------------------------------------- calib, image, scans, depth
def test_calib_round_trip_and_errors(tmp_path):
    c = tiny_calib()
    c["Tr"][0, 3] = 0.1 + 0.2                       # needs 17 digits: written with repr
    sk.write_calib(tmp_path / "calib.txt", c)
    back = sk.read_calib(tmp_path / "calib.txt")
    assert back.keys() == c.keys()
    for k in c:
        assert back[k].dtype == np.float64 and np.array_equal(back[k], c[k]), k
    assert back["Tr"].shape == (4, 4) and np.array_equal(back["Tr"][3], [0, 0, 0, 1])
    text = (tmp_path / "calib.txt").read_text()
    for key in ("Tr", "P2"):
        bad = tmp_path / f"no_{key}.txt"
        bad.write_text("\n".join(l for l in text.splitlines() if not l.startswith(key + ":")))
        with pytest.raises(DataFormatError, match=rf"no_{key}\.txt: missing {key}"):
            sk.read_calib(bad)
    short = tmp_path / "short.txt"
    short.write_text("\n".join(" ".join(l.split()[:-1]) if l.startswith("P2:") else l for l in text.splitlines()))
    with pytest.raises(DataFormatError, match="P2 has 11 values, expected 12"):
        sk.read_calib(short)


def test_image_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (375, 1242, 3), dtype=np.uint8)
    sk.write_image(tmp_path / "a.png", img)
    back = sk.read_image(tmp_path / "a.png")
    assert back.dtype == np.uint8 and np.array_equal(back, img)          # RGB order kept
    with pytest.raises(DataFormatError, match="image not found"):
        sk.read_image(tmp_path / "missing.png")
    (tmp_path / "bad.png").write_bytes(b"not a png at all")
    with pytest.raises(DataFormatError, match="bad.png: not a readable image"):
        sk.read_image(tmp_path / "bad.png")
    with pytest.raises(ValueError, match="smaller than the 1220x370 crop"):
        geometry.crop_top_left(img[:369])


def test_velodyne_depth_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(1000, 4)).astype(np.float32)
    sk.write_velodyne(tmp_path / "a.bin", pts)
    assert np.array_equal(sk.read_velodyne(tmp_path / "a.bin"), pts)
    raw = (tmp_path / "a.bin").read_bytes()                 # KITTI's layout: little-endian float32 x, y, z, r
    assert len(raw) == 16 * 1000 and raw[:16] == struct.pack("<4f", *pts[0].tolist())
    assert raw[-16:] == struct.pack("<4f", *pts[-1].tolist())
    (tmp_path / "b.bin").write_bytes(b"\0" * 18)
    with pytest.raises(DataFormatError, match="multiple of 16"):
        sk.read_velodyne(tmp_path / "b.bin")
    d = (rng.integers(0, 65536, (37, 50)) / 256.0).astype(np.float32)   # representable values
    sk.write_depth(tmp_path / "d.png", d)
    assert np.array_equal(sk.read_depth(tmp_path / "d.png"), d)
    with pytest.raises(ValueError, match="255.99"):
        sk.write_depth(tmp_path / "e.png", np.full((2, 2), 300.0))
    sk.write_image(tmp_path / "rgb.png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(DataFormatError, match="uint16"):
        sk.read_depth(tmp_path / "rgb.png")


def test_prediction_tree(tmp_path):
    rng = np.random.default_rng(4)
    learn = rng.integers(0, 20, DIMS).astype(np.uint8)
    path = sk.write_prediction(tmp_path / "pred", "11", "000005", learn)
    assert path == tmp_path / "pred" / "sequences" / "11" / "predictions" / "000005.label"
    raw = sk.read_prediction(tmp_path / "pred", "11", "000005")
    assert np.array_equal(raw, classes.to_raw(learn))
    assert np.array_equal(classes.to_learning(raw), learn)


def test_list_frames_and_splits(tiny_root):
    assert sk.list_frames(tiny_root) == [("00", "000000"), ("08", "000000"), ("08", "000001")]
    assert sk.list_frames(tiny_root, ["08"], require_label=True) == [("08", "000000")]
    assert sk.resolve_sequences(tiny_root, "train") == ["00"]
    assert sk.resolve_sequences(tiny_root, "val") == ["08"]
    with pytest.raises(DataFormatError, match="not found"):
        sk.resolve_sequences(tiny_root, ["05"])


# --------------------------------------------------------------------------- KITTI object
def _objects():
    return [
        ko.KittiObject("Car", 0.0, 0, -1.57, np.array([599.41, 156.4, 629.75, 189.25]),
                       np.array([1.52, 1.63, 3.88]), np.array([0.47, 1.49, 69.44]), -1.56),
        ko.KittiObject("Pedestrian", 0.125, 1, 0.3, np.array([1.0, 2.0, 3.0, 4.0]),
                       np.array([1.7, 0.6, 0.8]), np.array([1 / 3, 1.7, 12.0]), 0.1 + 0.2, score=0.875),
        ko.KittiObject("DontCare", -1, -1, -10, np.array([5.0, 229.89, 214.12, 367.61]),
                       np.array([-1.0, -1, -1]), np.array([-1000.0, -1000, -1000]), -10),
    ]


def test_label_2_round_trip_and_errors(tmp_path):
    objs = _objects()
    ko.write_label_2(tmp_path / "l.txt", objs)
    back = ko.read_label_2(tmp_path / "l.txt")
    assert back == objs                                          # exact, incl. 1/3 and 0.1 + 0.2
    lines = (tmp_path / "l.txt").read_text().splitlines()
    assert lines[0] == "Car 0.00 0 -1.57 599.41 156.40 629.75 189.25 1.52 1.63 3.88 0.47 1.49 69.44 -1.56"
    assert lines[2] == "DontCare -1 -1 -10 5.00 229.89 214.12 367.61 -1 -1 -1 -1000 -1000 -1000 -10"
    assert len(lines[1].split()) == 16
    (tmp_path / "bad.txt").write_text(lines[0] + "\n" + " ".join(lines[0].split()[:14]) + "\n")
    with pytest.raises(DataFormatError, match=r"bad\.txt: line 2: 14 fields, expected 15"):
        ko.read_label_2(tmp_path / "bad.txt")
    (tmp_path / "nan.txt").write_text(lines[0].replace("0.47", "x"))
    with pytest.raises(DataFormatError, match="non-numeric"):
        ko.read_label_2(tmp_path / "nan.txt")
    (tmp_path / "empty.txt").write_text("")
    assert ko.read_label_2(tmp_path / "empty.txt") == []


def test_object_calib_and_image_sets(tmp_path):
    c = tiny_calib()
    oc = {k: c[k] for k in ("P0", "P1", "P2", "P3")}
    oc["R0_rect"] = np.array([[0.9999128, 0.01009263, -0.008511932], [-0.01012729, 0.9999406, -0.004037671],
                              [0.008470675, 0.004123522, 0.9999556]])
    oc["Tr_velo_to_cam"] = c["Tr"]
    oc["Tr_imu_to_velo"] = np.eye(4)
    ko.write_object_calib(tmp_path / "c.txt", oc)
    back = ko.read_object_calib(tmp_path / "c.txt")
    assert back.keys() == oc.keys() and all(np.array_equal(back[k], oc[k]) for k in oc)
    text = (tmp_path / "c.txt").read_text()
    (tmp_path / "c2.txt").write_text("\n".join(l for l in text.splitlines() if not l.startswith("R0_rect")))
    with pytest.raises(DataFormatError, match="missing R0_rect"):
        ko.read_object_calib(tmp_path / "c2.txt")
    ko.write_image_set(tmp_path / "ImageSets" / "train.txt", ["000000", "000003"])
    assert ko.read_image_set(tmp_path / "ImageSets" / "train.txt") == ["000000", "000003"]
    (tmp_path / "bad.txt").write_text("000000\nabc\n")
    with pytest.raises(DataFormatError, match="'abc'"):
        ko.read_image_set(tmp_path / "bad.txt")


def test_objects_to_lidar_boxes_round_trip():
    a = 0.01                                                   # a small R0_rect tilt, as in KITTI
    R0 = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T = geometry.rect_from_velo(R0, tiny_calib()["Tr"])
    objs = _objects()
    boxes, labels = ko.objects_to_lidar_boxes(objs, T)
    assert boxes.dtype == np.float32 and boxes.shape == (2, 7) and labels.tolist() == [0, 1]
    loc, hwl, ry = geometry.lidar_box_to_camera(boxes.astype(np.float64), T)
    assert np.allclose(loc, [o.location for o in objs[:2]], atol=1e-4)
    assert np.allclose(hwl, [o.dims_hwl for o in objs[:2]], atol=1e-6)
    assert np.allclose(geometry.wrap_angle(ry - np.array([o.rotation_y for o in objs[:2]])), 0, atol=1e-6)
    assert ko.objects_to_lidar_boxes([objs[2]], T)[0].shape == (0, 7)


# --------------------------------------------------------------------------- the real samples
def test_real_semantic_kitti(kitti_samples):
    seqs = kitti_samples / "semantic_kitti"
    sizes = {("00", "000000"): (1241, 376), ("03", "000000"): (1242, 375), ("08", "000000"): (1226, 370),
             ("08", "000005"): (1226, 370)}
    assert sk.list_frames(seqs) == sorted(sizes)
    for (seq, frame), (w, h) in sizes.items():
        img = sk.read_image(sk.frame_paths(seqs, seq, frame)["image"])
        assert img.shape == (h, w, 3)
        crop = geometry.crop_top_left(img)
        assert crop.shape == (370, 1220, 3) and np.array_equal(crop, img[:370, :1220])
    c = sk.read_calib(seqs / "sequences" / "00" / "calib.txt")
    assert c["P2"][0, 0] == 718.856 and c["P2"][0, 2] == 607.1928 and c["P2"][2, 3] == 3.779761e-03
    assert c["Tr"][2, 3] == -2.921968648686e-01 and np.allclose(c["Tr"][:3, :3] @ c["Tr"][:3, :3].T, np.eye(3), atol=1e-6)
    p = sk.frame_paths(seqs, "08", "000000")
    counts = {s: int(sk.read_bits(p[s]).sum()) for s in ("bin", "invalid", "occluded")}
    raw = {s: np.unpackbits(np.frombuffer(p[s].read_bytes(), np.uint8)).sum() for s in counts}
    assert counts == raw and counts["bin"] == 12866 and counts["invalid"] == 404690
    # the old release's z shift: the frame's own scan lands in occupied voxels only after zshift
    pts = sk.read_velodyne(p["velodyne"])
    assert len(sk.read_point_labels(p["point_labels"], len(pts))) == len(pts)
    idx, inside = geometry.points_to_voxel_index(pts[:, :3])
    i = idx[inside]
    hit = {z: sk.read_bits(p["bin"], zshift=z)[i[:, 0], i[:, 1], i[:, 2]].mean() for z in (False, True)}
    assert hit[True] > 0.99 and hit[False] < 0.3


def test_real_files_rewrite_unchanged(kitti_samples, tmp_path):
    for f in sorted((kitti_samples / "semantic_kitti" / "sequences").glob("*/calib.txt")):
        sk.write_calib(tmp_path / "c.txt", sk.read_calib(f))
        assert (tmp_path / "c.txt").read_text() == f.read_text(), f
    for f in sorted((kitti_samples / "kitti_object" / "training" / "calib").glob("*.txt")):
        ko.write_object_calib(tmp_path / "c.txt", ko.read_object_calib(f))
        assert (tmp_path / "c.txt").read_text() == f.read_text(), f
    for f in sorted((kitti_samples / "kitti_object" / "training" / "label_2").glob("*.txt")):
        ko.write_label_2(tmp_path / "l.txt", ko.read_label_2(f))
        assert (tmp_path / "l.txt").read_text().rstrip("\n") == f.read_text().rstrip("\n"), f
    f = kitti_samples / "semantic_kitti" / "sequences" / "08" / "voxels" / "000005.invalid"
    sk.write_bits(tmp_path / "b", sk.read_bits(f))
    assert (tmp_path / "b").read_bytes() == f.read_bytes()


def test_real_kitti_object(kitti_samples):
    root = kitti_samples / "kitti_object"
    objs = ko.read_label_2(root / "training" / "label_2" / "000001.txt")
    assert [o.type for o in objs] == ["Truck", "Car", "Cyclist", "DontCare", "DontCare", "DontCare", "DontCare"]
    assert objs[3].location.tolist() == [-1000, -1000, -1000] and objs[3].rotation_y == -10
    calib = ko.read_object_calib(root / "training" / "calib" / "000000.txt")
    assert calib["R0_rect"].shape == (3, 3) and calib["Tr_velo_to_cam"].shape == (4, 4)
    T = ko.velo_to_rect(calib)
    boxes, labels = ko.objects_to_lidar_boxes(ko.read_label_2(root / "training" / "label_2" / "000000.txt"), T)
    assert labels.tolist() == [1]                                 # the pedestrian
    pts = sk.read_velodyne(root / "training" / "velodyne" / "000000.bin")
    n_in = int(geometry.points_in_boxes(pts[:, :3], boxes).sum())
    assert n_in > 100                                            # the scan sees the pedestrian at 8.4 m
    assert len(ko.read_image_set(root / "ImageSets" / "train.txt")) == 3712
    assert len(ko.read_image_set(root / "ImageSets" / "val.txt")) == 3769
    assert ko.list_object_frames(root, "train") == ["000000", "000003"]
    for fr in ko.list_object_frames(root):
        assert geometry.crop_top_left(sk.read_image(root / "training" / "image_2" / f"{fr}.png")).shape == (370, 1220, 3)
