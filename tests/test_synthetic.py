"""The synthetic street world (issue 3): determinism, formats, box/voxel/image consistency,
visibility masks, class frequencies, bad input, interrupted writes, layouts that always end
(issue 12), KITTI's geometry and object statistics (issue 12: ground height and kerbs, the
unknown share, class presence, pedestrian sizes, label_2 distance), and every vectorised
routine of the renderer and the visibility tests against a slow reference."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ocsop_lite import classes, geometry
from ocsop_lite.cli import main as cli_main
from ocsop_lite.config import FULL_DIMS, get_config
from ocsop_lite.errors import SceneGenerationError
from ocsop_lite.data import kitti_object as ko
from ocsop_lite.data import semantic_kitti as sk
from ocsop_lite.data import synthetic as S
from ocsop_lite.data.synthetic import frame as F
from ocsop_lite.data.synthetic import layout as LA
from ocsop_lite.data.synthetic import render as R
from ocsop_lite.data.synthetic import shapes as SH
from ocsop_lite.data.synthetic import visibility as V
from ocsop_lite.data.synthetic.road import sample_road
from ocsop_lite.data.synthetic.writer import VAL_INDEX_OFFSET

SEED = 3
ALLOWED = {"Car": {SH.CAR}, "Pedestrian": {SH.PERSON}, "Cyclist": {SH.BICYCLIST, SH.MOTORCYCLIST},
           "Truck": {SH.TRUCK}, "Tram": {SH.OTHER_VEHICLE}, "Misc": {SH.BICYCLE, SH.MOTORCYCLE}}


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """One train frame (seq 00 camera) and one val frame (seq 08), in memory and on disk."""
    out = tmp_path_factory.mktemp("synthetic")
    specs = S.plan_frames(1, 1, 1)
    mem = []
    for spec in specs:
        f = S.generate_frame(SEED, spec.index, S.camera_for_sequence(spec.sequence))
        S.write_frame(out, spec, SEED, frame=f)
        sk.write_calib(sk.sequence_dir(out / "semantic_kitti", spec.sequence) / "calib.txt",
                       S.camera_for_sequence(spec.sequence).calib_txt())
        mem.append((spec, f))
    ko.write_image_set(out / "kitti_object/ImageSets/train.txt", ["000000"])
    ko.write_image_set(out / "kitti_object/ImageSets/val.txt", ["000001"])
    return out, mem


def _files(root: Path):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------- determinism, formats
def test_same_seed_same_bytes(frames, tmp_path):
    out, mem = frames
    spec = mem[0][0]
    S.write_frame(tmp_path, spec, SEED)
    a, b = _files(tmp_path), {k: v for k, v in _files(out).items() if k in _files(tmp_path)}
    assert set(a) == set(b) and len(a) >= 11
    for k in a:
        assert a[k] == b[k], f"{k} differs between two runs with the same seed"
    other = S.generate_scene(S.frame_rng(SEED + 1, spec.index))
    assert len(other.prims) != len(mem[0][1]["scene"].prims) or not np.allclose(
        other.prims.centre[:5], mem[0][1]["scene"].prims.centre[:5])


def test_files_pass_the_readers(frames):
    out, mem = frames
    root = out / "semantic_kitti"
    assert sk.list_frames(root) == [("00", "000000"), ("08", "000000")]
    for spec, f in mem:
        p = sk.frame_paths(root, spec.sequence, spec.frame)
        np.testing.assert_array_equal(classes.to_learning(sk.read_label(p["label"])), f["labels"])
        for k in ("invalid", "bin", "occluded"):
            np.testing.assert_array_equal(sk.read_bits(p[k]), f[k])
        img = sk.read_image(p["image"])
        cam = S.camera_for_sequence(spec.sequence)
        assert img.shape == (cam.size[1], cam.size[0], 3)
        np.testing.assert_array_equal(img, f["image"])
        np.testing.assert_allclose(sk.read_depth(p["depth"]), f["depth"], atol=1 / 512 + 1e-6)
        np.testing.assert_array_equal(sk.read_velodyne(p["velodyne"]), f["scan"])
        calib = sk.read_calib(sk.sequence_dir(root, spec.sequence) / "calib.txt")
        np.testing.assert_array_equal(calib["P2"], cam.P2)
        np.testing.assert_array_equal(calib["Tr"], cam.Tr)
        assert ko.read_label_2(p["label_2"]) == f["kitti"]
        q = ko.object_paths(out / "kitti_object", spec.object_id)
        oc = ko.read_object_calib(q["calib"])
        np.testing.assert_array_equal(ko.velo_to_rect(oc), cam.Tr)
        assert ko.read_label_2(q["label_2"]) == f["kitti"]
    assert ko.list_object_frames(out / "kitti_object", "train") == ["000000"]
    assert ko.list_object_frames(out / "kitti_object", "val") == ["000001"]


def test_foundation_dataset_reads_data_samples():
    from ocsop_lite.data.dataset import KittiObjectDataset, SemanticKITTIDataset

    root = Path(__file__).resolve().parents[1] / "data_samples"
    cfg = get_config("lite")
    for split in ("train", "val"):
        item = SemanticKITTIDataset(root / "semantic_kitti", cfg, split=split)[0]
        assert tuple(item["target"].shape) == cfg.grid.dims
        assert bool(item["has_depth"]) and item["boxes"].shape[1] == 7
        t = item["target"]
        assert ((t > 0) & (t < 255)).any() and (t == 255).any()
    assert len(KittiObjectDataset(root / "kitti_object", cfg, split="train")) == 1


# --------------------------------------------------------------------------- boxes
def test_box_corners_project_onto_their_2d_bbox(frames):
    out, mem = frames
    n = 0
    for spec, f in mem:
        q = ko.object_paths(out / "kitti_object", spec.object_id)
        calib = ko.read_object_calib(q["calib"])
        W, H = S.camera_for_sequence(spec.sequence).size
        T = ko.velo_to_rect(calib)
        for o in ko.read_label_2(q["label_2"]):
            if o.type == "DontCare":                     # beyond KITTI's annotation range: 2D box only
                assert (o.bbox[:2] >= 0).all() and o.bbox[2] <= W - 1 and o.bbox[3] <= H - 1
                continue
            assert o.location[2] <= F.LABEL_MAX_DEPTH
            box = geometry.camera_box_to_lidar(o.location[None], o.dims_hwl[None], np.array([o.rotation_y]), T)
            c = geometry.transform_points(T, geometry.box_corners(box)[0])           # (8, 3) rect frame
            hom = np.c_[c, np.ones(8)] @ calib["P2"].T
            uv = hom[:, :2] / hom[:, 2:]
            bb = np.r_[np.clip(uv.min(0), 0, (W - 1, H - 1)), np.clip(uv.max(0), 0, (W - 1, H - 1))]
            np.testing.assert_allclose(o.bbox, bb, atol=0.006)
            raw = np.r_[uv.min(0), uv.max(0)]
            area = (raw[2] - raw[0]) * (raw[3] - raw[1])
            assert abs(o.truncated - (1 - (bb[2] - bb[0]) * (bb[3] - bb[1]) / area)) < 0.006
            assert o.occluded in (0, 1, 2) and o.type in ALLOWED
            n += 1
    assert n >= 3


def test_voxels_inside_each_box_have_its_class(frames):
    out, mem = frames
    centres = geometry.voxel_centres()                                   # (X, Y, Z, 3)
    checked = 0
    for spec, f in mem:
        p = sk.frame_paths(out / "semantic_kitti", spec.sequence, spec.frame)
        T = sk.read_calib(sk.sequence_dir(out / "semantic_kitti", spec.sequence) / "calib.txt")["Tr"]
        labels = classes.to_learning(sk.read_label(p["label"]))
        for o in ko.read_label_2(p["label_2"]):
            if o.type == "DontCare":
                continue
            box = geometry.camera_box_to_lidar(o.location[None], o.dims_hwl[None], np.array([o.rotation_y]), T)[0]
            r = box[3:6].max()
            lo, _ = geometry.points_to_voxel_index((box[:3] - r)[None])
            hi, _ = geometry.points_to_voxel_index((box[:3] + r)[None])
            lo, hi = np.clip(lo[0], 0, FULL_DIMS), np.clip(hi[0] + 1, 0, FULL_DIMS)
            sub_c = centres[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].reshape(-1, 3)
            sub_l = labels[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].reshape(-1)
            inside = geometry.points_in_boxes(sub_c, box[None])[0]
            # the box stands on the ground, which is not on a voxel boundary: the voxels of its
            # bottom layer (centre within one voxel of the box's bottom) also hold the ground
            contact = sub_c[:, 2] < box[2] - box[5] / 2 + 0.2
            assert set(sub_l[inside & contact].tolist()) <= ALLOWED[o.type] | set(V.GROUND_CLASSES) | {0}
            lab = sub_l[inside & ~contact]
            lab = lab[lab > 0]
            assert set(lab.tolist()) <= ALLOWED[o.type], (o.type, np.unique(lab))
            if inside.sum() > 10:
                assert len(lab) > 0, f"{o.type} box holds no voxel of its class"
                checked += 1
    assert checked >= 3


def test_box_is_tight_around_object_primitives(frames):
    scene = frames[1][1][1]["scene"]
    pr = scene.lidar_prims                      # boxes are LiDAR-frame boxes
    assert not np.allclose(scene.tilt, np.eye(3))
    for ob in scene.objects[:10]:
        mine = np.flatnonzero(pr.inst == ob.inst)
        pts = []
        for n in mine:                          # sample the surfaces of the object's primitives
            rng = np.random.default_rng(n)
            q = rng.normal(size=(200, 3))
            q /= np.abs(q).max(axis=1, keepdims=True) if pr.kind[n] == SH.BOX else np.linalg.norm(q, axis=1, keepdims=True)
            pts.append(pr.centre[n] + (q * pr.half[n] * 0.999) @ pr.R[n].T)
        pts = np.concatenate(pts)
        inside = geometry.points_in_boxes(pts, (ob.box + np.r_[0, 0, 0, 1e-6, 1e-6, 1e-6, 0])[None])[0]
        assert inside.all(), SH.KITTI_TYPE[ob.cls]


# --------------------------------------------------------------------------- image, voxels, masks
def _camera_hits(f, cam):
    origin, dirs, z0 = R.camera_rays(cam.P2, cam.Tr, *cam.size)
    d = f["depth"]
    hit = d > 0
    pts = origin + (d[hit] - z0)[:, None].astype(np.float64) * dirs[hit]
    return pts, hit


def test_unknown_mask_never_covers_a_voxel_seen_by_the_camera(frames):
    for spec, f in frames[1]:
        cam = S.camera_for_sequence(spec.sequence)
        pts, _ = _camera_hits(f, cam)
        flat = V.points_to_flat_index(pts)
        assert len(flat) > 10000
        assert not f["invalid"].reshape(-1)[flat].any()
        # free space half-way to the surface: observed, except where the voxel centre leaves the
        # image at its border or crosses a depth edge (< 3 %)
        origin, dirs, z0 = R.camera_rays(cam.P2, cam.Tr, *cam.size)
        hit = f["depth"] > 0
        mid = V.points_to_flat_index(origin + 0.5 * (f["depth"][hit] - z0)[:, None] * dirs[hit])
        assert f["invalid"].reshape(-1)[mid].mean() < 0.03
        # what is invalid is mostly behind surfaces or out of view, and the masks are consistent
        assert 0.05 < f["invalid"].mean() < 0.6
        assert not (f["bin"] & f["invalid"]).any()
        # .occluded: behind the first surface from the current pose (never a voxel the scan hit)
        assert not (f["occluded"] & f["bin"]).any()
        assert 0.1 < f["occluded"].mean() < 0.9 and (f["occluded"] != f["invalid"]).any()


def test_image_shows_what_the_voxels_hold(frames):
    for spec, f in frames[1]:
        cam = S.camera_for_sequence(spec.sequence)
        scene = f["scene"]
        pts, hit = _camera_hits(f, cam)
        pid = f["pid"][hit]
        pix_cls = np.where(pid >= 0, scene.prims.cls[np.maximum(pid, 0)],
                           scene.road.ground_class(pts[:, 0], pts[:, 1]))
        idx, inside = geometry.points_to_voxel_index(pts)
        vox = f["labels"][tuple(idx[inside].T)]
        assert (vox > 0).mean() > 0.99                     # the surface seen lies in an occupied voxel
        assert (vox == pix_cls[inside]).mean() > 0.93      # of the same class (boundaries differ)


def test_class_frequencies_within_bounds(frames):
    cv = sum(np.bincount(f["labels"][~f["invalid"]], minlength=20) for _, f in frames[1]).astype(float)
    pct = 100 * cv / cv[1:].sum()
    bounds = {SH.ROAD: (5, 40), SH.SIDEWALK: (2, 25), SH.BUILDING: (0.5, 35), SH.VEGETATION: (10, 65),
              SH.TERRAIN: (1, 35), SH.CAR: (1, 15), SH.POLE: (0.02, 2), SH.TRUNK: (0.05, 3)}
    for c, (lo, hi) in bounds.items():
        assert lo <= pct[c] <= hi, f"{classes.CLASS_NAMES[c]}: {pct[c]:.2f} % outside [{lo}, {hi}]"
    assert 2 <= pct[1:9].sum() <= 25                       # foreground share
    n_obj = sum(len(f["kitti"]) for _, f in frames[1])
    assert n_obj >= 6                                       # several objects in view per frame


# --------------------------------------------------------------------------- KITTI's statistics (issue 12)
def _visibility_only(seed, index, seq):
    """A frame's scene, labels and unknown mask without shading the image (the expensive part)."""
    cam = S.camera_for_sequence(seq)
    rng = S.frame_rng(seed, index)
    scene = S.generate_scene(rng)
    view = F.render_camera(scene, cam, rng, shade=False)
    labels = F.voxel_labels(scene)
    scan = F.scan_lidar(scene, rng)
    vis = F.drive_visibility(scene, labels, view["depth"], cam, view["hits"], scan)
    return scene, labels, ~vis["observed"], scan


@pytest.fixture(scope="module")
def unknown_frames():
    """Three train (seq 00 camera) and three val (seq 08) frames of seed 5, without images."""
    return {split: [_visibility_only(5, off + j, seq) for j in range(3)]
            for split, off, seq in (("train", 0, "00"), ("val", VAL_INDEX_OFFSET, "08"))}


def test_unknown_share_like_semantic_kitti(unknown_frames):
    """SemanticKITTI's grids are 19-25 % .invalid (shipped real samples), its top layers ~0 %, the
    layer below the road ~80 %.  Ours: the drive's line-of-sight rule, per split."""
    for split, frames in unknown_frames.items():
        inv = np.stack([f[2] for f in frames])                               # (3, X, Y, Z)
        share = inv.mean()
        assert 0.1 <= share <= 0.32, f"{split}: {share:.3f} of the grid unknown"
        assert all(0.03 <= x.mean() <= 0.6 for x in inv)                    # a frame of big buildings: ~0.55
        layers = inv.mean(axis=(0, 1, 2))                                    # (Z,)
        assert layers[0] > 0.9                                               # underground
        free_top = np.stack([f[1][:, :, 24:] == 0 for f in frames])          # open sky above the scans' occluders
        assert inv[..., 24:][free_top].mean() < 0.1                           # (behind low walls it stays unknown)
        for scene, labels, invalid, _ in frames:
            assert len(scene.drive) >= 6 and (scene.drive[:, 0] < -5).sum() >= 2    # poses behind the ego


def test_drive_line_of_sight_rule():
    """One pose; a wall standing on the ground (top 1.5 m above the LiDAR) occludes, a wall floating
    above OCCLUDER_TOP_Z does not (SemanticKITTI's scans have no point there), the ground does."""
    P = SH.PrimList()
    P.add(SH.BOX, (20.0, 8.0, (SH.GROUND_Z + 1.5) / 2), (0.2, 3.0, (1.5 - SH.GROUND_Z) / 2), SH.BUILDING, (1, 1, 1))
    P.add(SH.BOX, (20.0, -8.0, 3.45), (0.2, 3.0, 0.95), SH.BUILDING, (1, 1, 1))
    scene = LA.Scene(road=sample_road(np.random.default_rng(9)), prims=P.finish(), objects=[],
                     drive=np.zeros((1, 3)), sun=np.array([0, 0, 1.0]), sky=((1, 1, 1), (1, 1, 1)), haze=300.0,
                     ground_tint=np.ones(3))
    observed = np.zeros(int(np.prod(FULL_DIMS)), bool)
    F.observe_from_drive(scene, observed, np.zeros_like(observed))
    observed = observed.reshape(FULL_DIMS)

    def at(*p):
        idx, ok = geometry.points_to_voxel_index(np.array([p]))
        assert ok[0]
        return observed[tuple(idx[0])]

    assert not at(30.0, 8.0, 0.5)            # behind the standing wall
    assert at(30.0, -8.0, 4.0)               # behind the floating one
    assert at(10.0, 4.0, 0.2) and at(25.0, 0.0, 4.2)
    assert not at(10.0, 0.0, -1.95)          # underground
    assert at(10.0, 0.0, SH.GROUND_Z + 0.02)  # the ground's own voxel


def test_ground_height_and_kerb(unknown_frames):
    """Road surface about 1.73 m below the LiDAR (real KITTI: road scan points' median -1.68 m in
    the volume of 08/000000), in layer 1 of the grid; sidewalks raised by a kerb of 0.10-0.15 m."""
    kerbs_checked = 0
    for frames in unknown_frames.values():
        for scene, labels, _, scan in frames:
            pts = scan["points"]
            w = scene.to_world(pts)
            inside = (pts[:, 0] > 0) & (pts[:, 0] < 51.2) & (np.abs(pts[:, 1]) < 25.6)
            cls = scene.road.ground_class(w[:, 0], w[:, 1])
            low = w[:, 2] < SH.GROUND_Z + 0.3                                # ground returns, not objects
            road_z = np.median(pts[inside & low & (cls == SH.ROAD) & ~scene.road.raised(w[:, 0], w[:, 1]), 2])
            assert -1.80 < road_z < -1.66, road_z
            walk = inside & low & (cls == SH.SIDEWALK) & scene.road.raised(w[:, 0], w[:, 1])
            if walk.sum() > 100:
                step = np.median(w[walk, 2]) - SH.GROUND_Z
                assert abs(step - scene.road.kerb) < 0.01 and 0.1 <= scene.road.kerb <= 0.15
                kerbs_checked += 1
            k_road = np.argwhere(labels == SH.ROAD)[:, 2]
            assert np.isin(k_road, (1, 2)).mean() > 0.9 and (k_road == 1).mean() > 0.4
            assert set(np.unique(k_road)) <= {0, 1, 2}
            k_walk = np.argwhere(labels == SH.SIDEWALK)[:, 2]
            assert set(np.unique(k_walk)) <= {0, 1, 2, 3} and (k_walk >= 1).mean() > 0.9
            tilt_deg = np.degrees(np.arccos(np.clip(scene.tilt[2, 2], -1, 1)))
            assert tilt_deg <= np.degrees(LA.TILT_MAX) * math.sqrt(2) + 1e-9
    assert kerbs_checked >= 1, "no frame had enough raised-sidewalk returns to measure the kerb"


LAYOUTS = [(seed, index) for seed in (11, 12) for index in [*range(60), *range(10_000_000, 10_000_020)]]


@pytest.fixture(scope="module")
def layouts():
    return [LA.generate_scene(LA.frame_rng(seed, index)) for seed, index in LAYOUTS]


def test_every_class_in_view_in_a_quarter_of_the_layouts(layouts):
    """Each object class has an object in the camera's view of the volume (``layout.in_view``) in
    >= 25 % of 160 layouts (before issue 12: truck 10 %, other-vehicle 6 %, motorcyclist 14 %)."""
    for c in range(1, 9):
        share = np.mean([any(o.cls == c and LA.in_view(o.box) for o in sc.objects) for sc in layouts])
        assert share >= 0.25, f"{classes.CLASS_NAMES[c]} in view in {share:.0%} of the layouts"


def test_pedestrians_have_kitti_sizes_and_step_out_between_cars(layouts):
    """Pedestrian boxes in KITTI label_2's ranges (l 0.65-1.20, w 0.5-0.8, h 1.5-1.9 m: the box holds
    the stride; before issue 12 they were 0.32-0.43 m long); some people stand in the gaps of the
    parked rows and some cyclists ride the cycle path behind them (partly hidden)."""
    lwh = np.array([o.box[3:6] for sc in layouts for o in sc.objects if o.cls == SH.PERSON])
    assert len(lwh) > 300
    assert (lwh[:, 0] > 0.6).all() and (lwh[:, 0] < 1.25).all() and 0.75 < np.median(lwh[:, 0]) < 0.95
    assert (lwh[:, 1] > 0.45).all() and (lwh[:, 1] < 0.85).all()
    assert (lwh[:, 2] > 1.45).all() and (lwh[:, 2] < 1.95).all()
    in_gap = behind_row = 0
    for sc in layouts:
        road = sc.road
        for o in sc.objects:
            w = sc.to_world(o.box[:3])
            _, d = road.to_sd(w[0], w[1])
            for side, (sign, edge) in enumerate(road.side_edges()):
                e = sign * (d - edge)
                if o.cls == SH.PERSON and 0 < e < road.park[side]:
                    in_gap += 1
                if o.cls == SH.BICYCLIST and road.park[side] > 0 and road.park[side] < e < road.park[side] + 1.2:
                    behind_row += 1
    assert in_gap >= 0.2 * len(layouts) and behind_row >= 0.1 * len(layouts)


def test_label_2_keeps_kitti_range_and_fov(frames):
    """Labelled rows within 70 m (camera z) and in the image; farther visible objects are DontCare."""
    n = 0
    for spec, f in frames[1]:
        W, H = S.camera_for_sequence(spec.sequence).size
        for o in f["kitti"]:
            assert (o.bbox[2] > o.bbox[0]) and (o.bbox[3] > o.bbox[1]) and o.bbox[2] <= W - 1 and o.bbox[3] <= H - 1
            if o.type != "DontCare":
                assert 0 < o.location[2] <= F.LABEL_MAX_DEPTH
                n += 1
        assert len(f["boxes"]) == sum(o.type != "DontCare" for o in f["kitti"])
    assert n >= 6


def test_world_and_lidar_frames_agree():
    scene = LA.generate_scene(LA.frame_rng(7, 3))
    rng = np.random.default_rng(0)
    p = rng.normal(size=(20, 3)) * 10
    np.testing.assert_allclose(scene.to_lidar(scene.to_world(p)), p, atol=1e-12)
    cam = S.camera_for_sequence("00")
    hom = np.c_[p, np.ones(20)]
    np.testing.assert_allclose((np.c_[scene.to_world(p), np.ones(20)] @ scene.world_Tr(cam.Tr).T), hom @ cam.Tr.T,
                               atol=1e-9)
    lp = scene.lidar_prims
    np.testing.assert_allclose(lp.centre, scene.to_lidar(scene.prims.centre), atol=1e-12)
    # the street plane is z = GROUND_Z in the world frame, tilted in the LiDAR frame
    xy = rng.uniform(-20, 50, (10, 2))
    z = V.street_plane_z(xy[:, 0], xy[:, 1], scene.tilt)
    np.testing.assert_allclose(scene.to_world(np.c_[xy, z])[:, 2], SH.GROUND_Z, atol=1e-12)


# --------------------------------------------------------------------------- bad input, interruption
def test_bad_arguments_give_clear_errors(tmp_path, capsys):
    assert cli_main(["make-data", "--out", str(tmp_path / "x"), "--frames", "-1", "--quiet"]) == 2
    assert "--frames must be a non-negative integer" in capsys.readouterr().err
    assert cli_main(["make-data", "--out", str(tmp_path / "x"), "--frames", "0", "--val-frames", "0"]) == 2
    assert cli_main(["make-data", "--out", str(tmp_path / "x"), "--frames", "30",
                     "--frames-per-sequence", "2", "--quiet"]) == 2
    assert "raise --frames-per-sequence" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert cli_main(["make-data", "--out", str(blocker / "sub"), "--frames", "1", "--quiet"]) == 2
    assert "cannot write" in capsys.readouterr().err
    with pytest.raises(ValueError):
        S.frame_rng(-1, 0)
    with pytest.raises(ValueError):
        S.camera_for_sequence("42")


def test_interrupted_frame_is_not_listed(frames, tmp_path, monkeypatch):
    spec, f = frames[1][0]

    def boom(path, rgb):
        raise KeyboardInterrupt

    monkeypatch.setattr(sk, "write_image", boom)
    with pytest.raises(KeyboardInterrupt):
        S.write_frame(tmp_path, spec, SEED, frame=f)
    root = tmp_path / "semantic_kitti"
    assert sk.frame_paths(root, spec.sequence, spec.frame)["label"].exists()     # earlier files are there,
    assert sk.list_frames(root) == []                                             # but the frame is absent
    assert not list(tmp_path.rglob("*.tmp"))                                      # and no temp file is left


def test_plan_frames_split_by_sequence():
    specs = S.plan_frames(5, 2, 2)
    assert [(s.sequence, s.frame) for s in specs] == [("00", "000000"), ("00", "000001"), ("01", "000000"),
                                                      ("01", "000001"), ("02", "000000"), ("08", "000000"),
                                                      ("08", "000001")]
    assert [s.object_id for s in specs] == [f"{i:06d}" for i in range(7)]
    assert set(s.sequence for s in specs if s.split == "train") <= set(sk.SPLITS["train"])
    assert S.plan_frames(9, 1, 3)[-1].index == S.plan_frames(1, 1, 3)[-1].index     # val independent of N


# --------------------------------------------------------------------------- layouts always end (issue 12)
HUNG_BEFORE = [(3, 48), (3, 74), (3, 161), (0, 196), (0, 10_000_059)]     # looped forever before the junction fix
NO_HANG_SCRIPT = """
import json
from ocsop_lite.data.synthetic import layout
most = {}
step = layout.LoopGuard.step

def counting(self):
    step(self)
    kind = self.what.split(" (")[0]
    most[kind] = max(most.get(kind, 0), self.n)

layout.LoopGuard.step = counting
streams = [(seed, index) for seed in (0, 1, 2, 3) for index in [*range(400), *range(10_000_000, 10_000_100)]]
for seed, index in streams:
    layout.generate_scene(layout.frame_rng(seed, index))
print(json.dumps({"streams": streams, "most_passes": most}))
"""


def test_2000_layouts_end():
    """2000 scene layouts (four seeds, train and val indices, the five streams that hung among them)
    in a subprocess with a time limit, so a hang fails the test instead of blocking the run
    (52 s, 26 ms a layout, at load 1.6 on this 2-core machine; 224 s seen at load 8, hence the
    600 s limit).  Every layout loop stays far below its guard."""
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", NO_HANG_SCRIPT], cwd=root, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.splitlines()[-1])
    streams = {tuple(x) for x in res["streams"]}
    assert len(streams) == 2000 and set(HUNG_BEFORE) <= streams
    assert set(res["most_passes"]) == {"tree row", "street lamp", "plot", "parking-lot bay", "parked row"}
    assert max(res["most_passes"].values()) < LA.LOOP_LIMIT / 10, res["most_passes"]


def test_layout_guard_names_seed_and_index(monkeypatch, tmp_path, capsys):
    from ocsop_lite.data.synthetic import scene as SC

    monkeypatch.setattr(SC, "LOOP_LIMIT", 2)                 # LoopGuard reads the limit where it is defined
    with pytest.raises(SceneGenerationError, match=r"seed 3, frame index 48: the .* loop did not end after 2 passes"):
        LA.generate_scene(LA.frame_rng(3, 48))
    assert cli_main(["make-data", "--out", str(tmp_path / "g"), "--frames", "1", "--val-frames", "0",
                     "--seed", "5", "--workers", "1", "--quiet"]) == 2
    assert "seed 5, frame index 0" in capsys.readouterr().err


def test_parked_row_steps_past_the_junction_once():
    """Where the junction zone's far edge made the strict test of in_junction true by rounding for
    every car length, the row now goes on from the edge instead of restarting there."""
    for seed, index in HUNG_BEFORE:
        road = sample_road(LA.frame_rng(seed, index))
        past = road.junction_s + road.junction_w / 2 + max(road.walk) + 1.0
        lengths = np.linspace(1.5, 14.0, 50)
        assert all(road.in_junction(past + l / 2, l / 2 + 1.0) for l in lengths)       # the rounding that hung
        assert all(abs(past + l / 2 - road.junction_s) - (road.junction_w / 2 + max(road.walk) + l / 2 + 1.0)
                   > -1e-12 for l in lengths)                                           # on the edge, not inside
        scene = LA.generate_scene(LA.frame_rng(seed, index))
        s_obj, d_obj = road.to_sd(*np.array([o.box[:2] for o in scene.objects]).T)
        parked = np.zeros(len(s_obj), bool)
        for side, (sign, edge) in enumerate(road.side_edges()):
            e = sign * (d_obj - edge)
            parked |= (e > 0) & (e < road.park[side])
        assert (parked & (s_obj > past)).any()                                          # the parked row went on


# --------------------------------------------------------------------------- renderer vs references
def _random_prims(rng, n=12):
    P = SH.PrimList()
    for _ in range(n):
        R3 = SH.rot_z(rng.uniform(-3, 3)) @ SH.rot_y(rng.uniform(-1, 1)) @ SH.rot_x(rng.uniform(-1, 1))
        P.add(int(rng.integers(3)), (rng.uniform(5, 30), rng.uniform(-10, 10), rng.uniform(-1.5, 2)),
              rng.uniform(0.1, 2.0, 3), int(rng.integers(1, 20)), (0.5, 0.5, 0.5), R=R3,
              inst=int(rng.integers(-1, 3)))
    return P.finish()


def test_intersect_matches_ray_march():
    rng = np.random.default_rng(0)
    for kind in (SH.BOX, SH.CYLINDER, SH.ELLIPSOID):
        O = np.array([rng.uniform(-4, -2), rng.uniform(-1.5, 1.5), rng.uniform(-2.5, 2.5)])
        D = rng.normal(size=(300, 3))
        D[:, 0] = np.abs(D[:, 0]) + 0.3
        t, _ = R.intersect(kind, O, D)
        ts = np.linspace(0, 12, 24001)                                      # step 5e-4
        for k in range(len(D)):
            q = O + ts[:, None] * D[k]
            ins = V.inside_unit(kind, q, np.zeros(3))
            if ins.any():
                assert abs(t[k] - ts[np.argmax(ins)]) < 1e-3, (kind, k)
            else:
                assert not np.isfinite(t[k]) or np.isclose(np.abs(O + t[k] * D[k]).max(), 1.0, atol=1e-2)


def _intersect_reference(kind, O, D):
    """intersect as it was before it was split into hit_t and local_normals (every ray's t and
    normal in one pass), kept verbatim as the reference of the split."""
    Ox, Oy, Oz = O[..., 0], O[..., 1], O[..., 2]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if kind == 0:
            inv = 1.0 / D
            t1 = (-1.0 - O) * inv
            t2 = (1.0 - O) * inv
            tmin = np.minimum(t1, t2)
            tmax = np.maximum(t1, t2)
            t0, t1_, t2_ = tmin[:, 0], tmin[:, 1], tmin[:, 2]
            tn = np.maximum(np.maximum(t0, t1_), t2_)
            tf = np.minimum(np.minimum(tmax[:, 0], tmax[:, 1]), tmax[:, 2])
            hit = (tn <= tf) & (tn > 0)
            t = np.where(hit, tn, np.inf)
            axis = np.where((t0 >= t1_) & (t0 >= t2_), 0, np.where(t1_ >= t2_, 1, 2))
            nrm = np.zeros_like(D)
            rows = np.arange(len(D))
            nrm[rows, axis] = -np.sign(D[rows, axis])
            return t, nrm
        if kind == 1:
            a = D[:, 0] ** 2 + D[:, 1] ** 2
            b = Ox * D[:, 0] + Oy * D[:, 1]
            c = Ox ** 2 + Oy ** 2 - 1.0
            disc = b * b - a * c
            ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
            zs = Oz + ts * D[:, 2]
            side = (disc >= 0) & (a > 0) & (ts > 0) & (np.abs(zs) <= 1.0)
            t = np.where(side, ts, np.inf)
            nrm = np.stack([Ox + ts * D[:, 0], Oy + ts * D[:, 1], np.zeros_like(ts)], axis=1)
            outside = np.abs(Oz) > 1.0
            if np.any(outside):
                zc = np.where(Oz > 0, 1, -1).astype(O.dtype)
                tc = (zc - Oz) / D[:, 2]
                xc = Ox + tc * D[:, 0]
                yc = Oy + tc * D[:, 1]
                cap = outside & (tc > 0) & (xc * xc + yc * yc <= 1.0) & (tc < t)
                t = np.where(cap, tc, t)
                nrm[cap, :2] = 0.0
                nrm[cap, 2] = np.broadcast_to(zc, t.shape)[cap]
            return t, nrm
        b = D @ O if O.ndim == 1 else (D * O).sum(axis=1)
        c = float(O @ O) - 1.0 if O.ndim == 1 else (O * O).sum(axis=1) - 1.0
        a = (D * D).sum(axis=1)
        disc = b * b - a * c
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        t = np.where((disc >= 0) & (t > 0), t, np.inf)
        return t, O + t[:, None] * D


def test_hit_t_and_local_normals_are_intersect_split_in_two():
    """The casts ask hit_t for t and local_normals for the winners' normals only: bit for bit
    intersect's t and its rows, for one origin and per-ray origins, float32 and float64, with
    rays that miss, graze a face and run parallel to an axis."""
    rng = np.random.default_rng(3)
    for dtype in (np.float32, np.float64):
        for kind in (SH.BOX, SH.CYLINDER, SH.ELLIPSOID):
            for O in (np.array([-3.0, 0.4, 1.5], dtype), rng.uniform(-3, 3, (400, 3)).astype(dtype)):
                if O.ndim == 2:
                    O[np.abs(O).max(axis=1) < 1.2] = 2.5                      # origins outside the shape
                D = (rng.uniform(-1.3, 1.3, (400, 3)) - O).astype(dtype)     # most rays aimed at the shape
                D[:40, 0] = 0.0                                              # parallel to a face
                D[40:60, 2] = 0.0
                t, nl = _intersect_reference(kind, O, D)
                assert R.hit_t(kind, O, D).dtype == t.dtype and np.array_equal(R.hit_t(kind, O, D), t)
                t2, nl2 = R.intersect(kind, O, D)
                assert np.array_equal(t2, t) and np.array_equal(nl2, nl, equal_nan=True)
                assert R.intersect(kind, O, D, normals=False)[1] is None
                assert np.isfinite(t).sum() > 20
                for sel in (np.isfinite(t), np.flatnonzero(rng.random(400) < 0.3)):
                    got = R.local_normals(kind, O, D, t, sel)
                    assert got.dtype == nl.dtype and np.array_equal(got, nl[sel], equal_nan=True), (kind, dtype, O.ndim)
                if kind == SH.BOX:                                           # the column-wise slabs
                    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                        t1, t2 = (-1.0 - O) * (1.0 / D), (1.0 - O) * (1.0 / D)    # on the (n, 3) array
                        tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
                        tn = np.maximum(np.maximum(tmin[:, 0], tmin[:, 1]), tmin[:, 2])
                        tf = np.minimum(np.minimum(tmax[:, 0], tmax[:, 1]), tmax[:, 2])
                        tn2, tf2, lo = R._slabs(O, D)
                    assert np.array_equal(tn, tn2, equal_nan=True) and np.array_equal(tf, tf2, equal_nan=True)
                    assert all(np.array_equal(tmin[:, k], lo[k], equal_nan=True) for k in range(3))


def test_ray_bins_cell_ranges_match_query():
    """RayBins.cell_ranges (every rectangle at once, with a summed-area count) gives query's
    cells and the number of rays in them; cells() of those ranges is query's answer."""
    rng = np.random.default_rng(5)
    keys = rng.uniform(-3, 9, (3000, 2))
    bins = R.RayBins(keys, (-2.0, -1.0), (8.0, 7.5), 0.7)
    a0 = rng.uniform(-5, 10, 300)
    b0 = rng.uniform(-5, 10, 300)
    a1, b1 = a0 + rng.uniform(-1, 4, 300), b0 + rng.uniform(-1, 4, 300)
    i0, i1, j0, j1, count = bins.cell_ranges(a0, a1, b0, b1)
    assert (count == 0).sum() > 10 and (count > 0).sum() > 100
    for p in range(300):
        ref = bins.query(a0[p], a1[p], b0[p], b1[p])
        got = bins.cells(int(i0[p]), int(i1[p]), int(j0[p]), int(j1[p]))
        assert np.array_equal(got, ref) and count[p] == len(ref), p
        inside = ((keys[:, 0] >= a0[p]) & (keys[:, 0] <= a1[p]) & (keys[:, 1] >= b0[p]) & (keys[:, 1] <= b1[p])
                  & (keys[:, 0] >= -2.0) & (keys[:, 1] >= -1.0) & (keys[:, 0] <= 8.0) & (keys[:, 1] <= 7.5))   # binned
        assert set(np.flatnonzero(inside)) <= set(ref.tolist())               # a superset of the rays inside
    with pytest.raises(ValueError, match="rectangle bound a1 must be finite"):
        bins.cell_ranges(a0, np.where(np.arange(300) == 7, np.nan, a1), b0, b1)


def test_points_to_flat_index_matches_a_per_point_loop():
    rng = np.random.default_rng(9)
    dims, size, origin = (20, 12, 6), 0.4, (1.0, -2.4, -1.2)
    pts = rng.uniform((0.0, -3.0, -1.6), (9.5, 3.0, 1.6), (2000, 3))                # about half inside
    pts[:5] = np.nan
    pts[5:10] = np.inf
    pts[10] = [1.0, -2.4, -1.2]                                               # the first voxel's corner
    pts[11] = [1.0 + 20 * 0.4, 0.0, 0.0]                                      # just outside in x
    ref = []
    for p in pts:
        if not np.all(np.isfinite(p)):
            continue
        ijk = [math.floor((p[a] - origin[a]) / size) for a in range(3)]
        if all(0 <= ijk[a] < dims[a] for a in range(3)):
            ref.append((ijk[0] * dims[1] + ijk[1]) * dims[2] + ijk[2])
    got = V.points_to_flat_index(pts, dims, size, origin)
    assert got.dtype == np.int64 and got.tolist() == ref and len(ref) > 100 and ref[0] == 0


def test_ray_ends_index_equals_the_points_index():
    """The per-axis ray-end index gives points_to_flat_index's indices of viewpoint + t dirs,
    float32 directions and float32 ray parameters as observe_from_drive passes them (its finite
    hits), ends on voxel faces and outside the grid included."""
    rng = np.random.default_rng(10)
    dims, size, origin = (20, 12, 6), 0.4, (1.0, -2.4, -1.2)
    for case in range(20):
        vp = rng.uniform((0.0, -3.0, -1.6), (9.5, 3.0, 1.6))
        dirs = rng.normal(size=(3000, 3)).astype(np.float32)
        t = rng.uniform(0, 12, 3000).astype(np.float32)
        face = vp + t[10:20, None].astype(np.float64) * dirs[10:20]
        t[10:20] = ((np.floor((face[:, 0] - origin[0]) / size) * size + origin[0] - vp[0]) / dirs[10:20, 0])
        ok = np.isfinite(t)                                   # a ray parallel to a face: none here
        want = V.points_to_flat_index(vp + t[ok][:, None].astype(np.float64) * dirs[ok], dims, size, origin)
        got = V.ray_ends_to_flat_index(vp, t[ok], dirs[ok], dims, size, origin)
        assert got.dtype == np.int64 and np.array_equal(got, want) and len(want) > 100


def test_culled_cast_equals_brute_force():
    rng = np.random.default_rng(1)
    prims = _random_prims(rng, 25)
    cam = S.CAMERAS["08"]
    P2 = cam.P2.copy()
    P2[:2] *= 0.25                                                           # a 306 x 92 image, same geometry
    W, H = 306, 92
    origin, dirs, _ = R.camera_rays(P2, cam.Tr, W, H)
    culled = [[tuple(r)] for r in R.camera_rects(prims, P2, cam.Tr, W, H)]
    full = [[(0, H, 0, W)]] * len(prims)
    a = R.cast(origin, dirs, prims, culled, SH.GROUND_Z)
    b = R.cast(origin, dirs, prims, full, SH.GROUND_Z)
    # float32 products of differently sized batches may differ in the last bits
    np.testing.assert_allclose(a[0], b[0], rtol=1e-4)
    assert (a[1] == b[1]).mean() > 0.999
    assert (a[1] >= 0).sum() > 500
    ldirs = R.lidar_rays(256)
    vp = np.array([10.0, 1.0, 0.0])
    la = R.cast(vp, ldirs, prims, R.lidar_rects(prims, vp, 256), SH.GROUND_Z, normals=False)
    lb = R.cast(vp, ldirs, prims, [[(0, 64, 0, 256)]] * len(prims), SH.GROUND_Z, normals=False)
    assert (la[1] == lb[1]).mean() > 0.999
    np.testing.assert_allclose(la[0], lb[0], rtol=1e-4)
    assert (la[1] >= 0).sum() > 50


def _cast_pair_by_pair(origin, dirs, prims, rects, ground_z, normals=True):
    """The reference: every (primitive, rectangle) pair in turn, strict <, as cast's contract says."""
    H, W, _ = dirs.shape
    o = np.asarray(origin, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dirs[..., 2] < 0, (ground_z - o[2]) / dirs[..., 2], np.inf).astype(np.float32)
    t[t * np.linalg.norm(dirs, axis=-1) > 400.0] = np.inf
    pid = np.where(np.isfinite(t), -2, -1).astype(np.int32)
    nrm = np.zeros((H, W, 3), np.float32)
    nrm[..., 2] = 1.0
    A = prims.A.astype(np.float32)
    Oloc = np.einsum("pij,pj->pi", prims.A, o[None] - prims.centre)
    masks = []
    for n in range(len(prims)):
        for (r0, r1, c0, c1) in rects[n]:
            if r1 <= r0 or c1 <= c0:
                continue
            tt, nl = R.intersect(int(prims.kind[n]), Oloc[n].astype(np.float32), dirs[r0:r1, c0:c1].reshape(-1, 3) @ A[n].T)
            tt = tt.reshape(r1 - r0, c1 - c0)
            masks.append((n, r0, c0, np.isfinite(tt)))
            for i in range(r1 - r0):
                for j in range(c1 - c0):
                    if tt[i, j] < t[r0 + i, c0 + j]:
                        t[r0 + i, c0 + j] = tt[i, j]
                        pid[r0 + i, c0 + j] = n
                        nw = nl.reshape(r1 - r0, c1 - c0, 3)[i, j][None] @ A[n]
                        nrm[r0 + i, c0 + j] = nw / (np.linalg.norm(nw) + 1e-12)
    return t, pid, nrm, masks


@pytest.mark.parametrize("big", [0, 150, 10 ** 9])
def test_batched_cast_equals_pair_by_pair(monkeypatch, big):
    """cast batches the small pairs per shape kind and tests the big ones in turn: bit for bit
    the pair-by-pair result, ties included (every primitive twice: equal hits, earliest wins)."""
    monkeypatch.setattr(R, "BIG_PAIR", big)
    rng = np.random.default_rng(7)
    one = _random_prims(rng, 14)
    P = SH.PrimList()
    for _ in range(2):
        for n in range(len(one)):
            P.add(int(one.kind[n]), one.centre[n], one.half[n], int(one.cls[n]), (0.5, 0.5, 0.5), R=one.R[n],
                  inst=int(one.inst[n]))
    prims = P.finish()
    cam = S.CAMERAS["08"]
    P2 = cam.P2.copy()
    P2[:2] *= 0.06                                                           # a 74 x 22 image
    W, H = 74, 22
    origin, dirs, _ = R.camera_rays(P2, cam.Tr, W, H)
    # the copies get an extra big rectangle over the first copies' small ones: ties across the
    # pairs tested in turn and the batched ones
    rects = [[tuple(r)] + ([(0, H, 0, W)] if n >= len(one) else []) for n, r in
             enumerate(R.camera_rects(prims, P2, cam.Tr, W, H))]
    t, pid, nrm, sil = R.cast(origin, dirs, prims, rects, SH.GROUND_Z, silhouettes=True)
    rt, rpid, rnrm, masks = _cast_pair_by_pair(origin, dirs, prims, rects, SH.GROUND_Z)
    assert np.array_equal(t, rt) and np.array_equal(pid, rpid)
    np.testing.assert_allclose(nrm, rnrm, atol=1e-6)                         # a 1-row product may round otherwise
    assert (pid >= len(one)).sum() == 0 and (pid >= 0).sum() > 100          # ties went to the first copy
    ref = {}
    for n, r0, c0, m in masks:
        if prims.inst[n] >= 0:
            R._add_silhouette(ref, int(prims.inst[n]), r0, c0, m)
    assert ref.keys() == sil.keys()
    assert all(ref[k][:2] == sil[k][:2] and np.array_equal(ref[k][2], sil[k][2]) for k in ref)
    t2, pid2, _, _ = R.cast(origin, dirs, prims, rects, SH.GROUND_Z, normals=False)
    assert np.array_equal(t2, rt) and np.array_equal(pid2, rpid)


def test_projected_rects_match_per_primitive_reference():
    rng = np.random.default_rng(3)
    prims = _random_prims(rng, 40)
    P = SH.PrimList()
    for n in range(len(prims)):                                              # some behind, some across the camera plane
        c = prims.centre[n] - np.array([rng.choice([0.0, 12.0, 40.0]), 0.0, 0.0])
        P.add(int(prims.kind[n]), c, prims.half[n] * 2, int(prims.cls[n]), (0.5, 0.5, 0.5), R=prims.R[n])
    prims = P.finish()
    cam = S.CAMERAS["08"]
    W, H = 306, 92
    P2 = cam.P2.copy()
    P2[:2] *= 0.25
    M, near = P2 @ cam.Tr, 0.05
    got = R.projected_rects(prims, M, W, H, near)
    corners = R._prim_corners(prims)
    kinds = set()
    for n in range(len(prims)):
        h = corners[n] @ M[:, :3].T + M[:, 3]
        pts = [h[k] for k in range(8) if h[k, 2] > near]
        for a, b in R._CUBE_EDGES:                                           # the cube cut at w = near
            if (h[a, 2] - near) * (h[b, 2] - near) < 0:
                pts.append(h[a] + (near - h[a, 2]) / (h[b, 2] - h[a, 2]) * (h[b] - h[a]))
        kinds.add(len(pts) == 8 and (h[:, 2] > near).all() or (0 if not pts else 1))
        want = (0, 0, 0, 0)
        if pts:
            uv = np.array([p[:2] / p[2] for p in pts])
            c0, c1 = min(max(math.floor(uv[:, 0].min()), 0), W), min(max(math.ceil(uv[:, 0].max()) + 1, 0), W)
            r0, r1 = min(max(math.floor(uv[:, 1].min()), 0), H), min(max(math.ceil(uv[:, 1].max()) + 1, 0), H)
            if c1 > c0 and r1 > r0:
                want = (r0, r1, c0, c1)
        assert tuple(got[n]) == want, n
    assert kinds == {True, 0, 1}                                             # in front, behind and crossing all met


def test_voxelise_matches_per_voxel_loop():
    """Labels against a per-voxel loop: the ground surface (the street plane, tilted in the LiDAR
    frame so that it crosses layers, + the kerb where raised) owns the voxel that holds it in each
    column (every layer between the two heights where a kerb crosses the column), its class read
    at the plane point's world coordinates; primitives overwrite it, static world first, objects
    last, except the ground slabs (static boxes of a ground class)."""
    rng = np.random.default_rng(2)
    prims = _random_prims(rng, 15)
    road = sample_road(rng)
    road.kerb = 0.15
    tilt = SH.rot_y(0.004) @ SH.rot_x(-0.003)
    lab = V.voxelise(prims, road, tilt=tilt)
    assert len(np.unique(np.argwhere(np.isin(lab, V.GROUND_CLASSES))[:, 2])) >= 2      # the plane crosses layers
    xs, ys, zs = (geometry.voxel_centres()[..., i] for i in range(3))
    slab = (prims.inst < 0) & (prims.kind == SH.BOX) & np.isin(prims.cls, V.GROUND_CLASSES)
    order = list(np.flatnonzero((prims.inst < 0) & ~slab)) + list(np.flatnonzero(prims.inst >= 0))
    occ = np.argwhere(lab > 0)[::97][:300]
    cols = rng.integers(0, 256, (600, 2))
    zp = (SH.GROUND_Z - tilt[2, 0] * xs[cols[:, 0], cols[:, 1], 0] - tilt[2, 1] * ys[cols[:, 0], cols[:, 1], 0]) / tilt[2, 2]
    kp = np.floor((zp + 2.0) / 0.2).astype(int)
    near = np.c_[np.repeat(cols, 3, axis=0), np.clip(np.repeat(kp, 3) + np.tile([-1, 0, 1], 600), 0, 31)]
    kerbs = np.argwhere(np.isin(lab, V.GROUND_CLASSES).sum(axis=2) >= 2)                  # kerb columns
    assert len(kerbs) > 50
    kerbs = kerbs[rng.choice(len(kerbs), 40, replace=False)]
    kerb_vox = np.c_[np.repeat(kerbs, 5, axis=0), np.tile(np.arange(5), 40)]
    sample = np.concatenate([occ, near, kerb_vox, np.c_[rng.integers(0, 256, (900, 2)), rng.integers(0, 32, 900)]])
    for i, j, k in sample:
        p = np.array([xs[i, j, k], ys[i, j, k], zs[i, j, k]])
        z_plane = (SH.GROUND_Z - tilt[2, 0] * p[0] - tilt[2, 1] * p[1]) / tilt[2, 2]
        w = tilt @ np.array([p[0], p[1], z_plane])
        up = bool(road.raised(w[0], w[1]))
        k_low, k_high = (math.floor((z_plane + dz / tilt[2, 2] + 2.0) / 0.2) for dz in (0.0, road.kerb))
        corner_up = []
        for cx, cy in ((p[0] + a, p[1] + b) for a in (-0.1, 0.1) for b in (-0.1, 0.1)):
            cz = (SH.GROUND_Z - tilt[2, 0] * cx - tilt[2, 1] * cy) / tilt[2, 2]
            cw = tilt @ np.array([cx, cy, cz])
            corner_up.append(bool(road.raised(cw[0], cw[1])))
        kerb = any(c != up for c in corner_up)
        want = 0
        if (kerb and min(k_low, k_high) <= k <= max(k_low, k_high)) or (not kerb and k == (k_high if up else k_low)):
            want = int(road.ground_class(w[0], w[1]))
        for n in order:
            q = prims.A[n] @ (p - prims.centre[n])
            if V.inside_unit(int(prims.kind[n]), q, V.voxel_grow(prims, n)):
                want = int(prims.cls[n])
        assert lab[i, j, k] == want, (i, j, k)


def test_visibility_matches_per_voxel_loop():
    rng = np.random.default_rng(3)
    C = 128
    rimg = rng.uniform(2, 60, (64, C)).astype(np.float32)
    vp = (12.0, -2.0, 0.0)
    full = V.observed_by_lidar(rimg, vp)
    cand = rng.integers(0, full.size, 3000)
    np.testing.assert_array_equal(V.observed_by_lidar(rimg, vp, candidates=cand), full.reshape(-1)[cand])
    cen = geometry.voxel_centres().reshape(-1, 3)
    tol = 0.5 * math.sqrt(3) * 0.2
    for n in cand[:600]:
        d = cen[n] - vp
        el, az = math.atan2(d[2], math.hypot(d[0], d[1])), math.atan2(d[1], d[0])
        row = round((R.LIDAR_EL[0] - el) / (R.LIDAR_EL[0] - R.LIDAR_EL[1]))
        col = int((az + math.pi) / (2 * math.pi) * C) % C
        ok = 0 <= row < 64 and np.linalg.norm(d) <= rimg[row, col] + tol
        if abs((R.LIDAR_EL[0] - el) / (R.LIDAR_EL[0] - R.LIDAR_EL[1]) % 1 - 0.5) > 1e-3:   # not on a beam boundary
            assert full.reshape(-1)[n] == ok, n
    cam = S.CAMERAS["00"]
    W, H = cam.size
    depth = rng.uniform(0, 40, (H, W)).astype(np.float32)
    depth[depth < 5] = 0
    obs = V.observed_by_camera(depth, cam.P2 @ cam.Tr, cam.Tr).reshape(-1)
    M = cam.P2 @ cam.Tr
    for n in rng.integers(0, obs.size, 1500):
        h = M @ np.r_[cen[n], 1.0]
        z = (cam.Tr @ np.r_[cen[n], 1.0])[2]
        ok = False
        if h[2] > 0.05:
            u, v = round(h[0] / h[2]), round(h[1] / h[2])
            if 0 <= u < W and 0 <= v < H:
                ok = depth[v, u] == 0 or z <= depth[v, u] + tol
        assert obs[n] == ok, n


def test_sensor_visibility_matches_per_voxel_loop():
    """The drive's line-of-sight test: nearest ray of the tan-uniform rows, horizontal range + tol."""
    rng = np.random.default_rng(6)
    rows, C = 40, 96
    hr = rng.uniform(1, 60, (rows, C)).astype(np.float32)
    vp = (10.0, -3.0, 0.1)
    dims, size, origin = (32, 32, 8), 0.8, (0.0, -12.8, -2.0)
    full = V.observed_by_sensor(hr, vp, dims, size, origin)
    assert full.shape == dims and 0.2 < full.mean() < 0.95
    cols = rng.choice(32 * 32, 200, replace=False)
    np.testing.assert_array_equal(V.observed_by_sensor(hr, vp, dims, size, origin, columns=cols),
                                  full.reshape(-1, 8)[cols])
    step = (V.SENSOR_TAN[0] - V.SENSOR_TAN[1]) / (rows - 1)
    tol = 0.5 * math.sqrt(3) * size
    checked = 0
    for i, j, k in np.ndindex(*dims):
        c = np.array(origin) + (np.array([i, j, k]) + 0.5) * size
        d = c - vp
        rxy = math.hypot(d[0], d[1])
        r = (V.SENSOR_TAN[0] - d[2] / rxy) / step
        col = int((math.atan2(d[1], d[0]) + math.pi) / (2 * math.pi) * C) % C
        if abs(r % 1 - 0.5) < 1e-3:                                         # on a row boundary
            continue
        want = 0 <= round(r) < rows and rxy <= hr[round(r), col] + tol
        assert full[i, j, k] == want, (i, j, k)
        checked += 1
    assert checked > 8000


def test_sensor_rays_culled_cast_equals_brute_force():
    rng = np.random.default_rng(7)
    prims = _random_prims(rng, 25)
    rows, cols = 48, 192
    dirs = V.sensor_rays(rows, cols)
    np.testing.assert_allclose(np.linalg.norm(dirs[..., :2], axis=-1), 1.0, atol=1e-6)
    vp = np.array([12.0, 0.5, 0.0])
    a = R.cast(vp, dirs, prims, V.sensor_rects(prims, vp, rows, cols), SH.GROUND_Z, normals=False)
    b = R.cast(vp, dirs, prims, [[(0, rows, 0, cols)]] * len(prims), SH.GROUND_Z, normals=False)
    assert (a[1] == b[1]).mean() > 0.999 and (a[1] >= 0).sum() > 200
    np.testing.assert_allclose(a[0], b[0], rtol=1e-4)
    keep = V.reaches_volume(prims)
    c = R.cast(vp, dirs, prims, V.sensor_rects(prims, vp, rows, cols, keep=keep), SH.GROUND_Z, normals=False)
    assert set(np.unique(c[1][c[1] >= 0])) <= set(np.flatnonzero(keep))


def _rect_viewpoints(rng, prims, far: float) -> list[np.ndarray]:
    """Viewpoints for the culling-rectangle tests: a random one, one above primitive 0, one
    below primitive 1 (inside their footprints: every azimuth), one at x = ``far`` (out of range)."""
    lo, hi = prims.aabb()
    return [rng.uniform((-5, -15, -2), (35, 15, 3)), 0.5 * (lo[0] + hi[0]) + (0, 0, 3.0),
            0.5 * (lo[1] + hi[1]) - (0, 0, 3.0), np.array([far, 0.0, 0.0])]


def _lidar_rects_reference(prims, viewpoint, n_cols):
    """The per-primitive loop ``render.lidar_rects`` replaced (Python floats, ``math``)."""
    lo, hi = prims.aabb()
    vx, vy, vz = (float(v) for v in viewpoint)
    out = []
    for (lx, ly, lz), (hx, hy, hz) in zip(lo.tolist(), hi.tolist()):
        x0, y0, z0 = lx - vx, ly - vy, lz - vz
        x1, y1, z1 = hx - vx, hy - vy, hz - vz
        rmin = math.hypot(max(x0, 0.0, -x1), max(y0, 0.0, -y1))
        rmax = max(math.hypot(x, y) for x in (x0, x1) for y in (y0, y1))
        if rmin > R.LIDAR_MAX_RANGE:
            out.append([])
            continue
        el_hi = math.atan2(z1, rmin if z1 > 0 else rmax)
        el_lo = math.atan2(z0, rmin if z0 < 0 else rmax)
        r0 = min(max(math.floor((R.EL0 - el_hi) / R.LIDAR_EL_STEP), 0), R.LIDAR_ROWS)
        r1 = min(max(math.ceil((R.EL0 - el_lo) / R.LIDAR_EL_STEP) + 1, 0), R.LIDAR_ROWS)
        if r1 <= r0:
            out.append([])
        elif rmin == 0.0:
            out.append([(r0, r1, 0, n_cols)])
        else:
            out.append(R.column_spans(x0, x1, y0, y1, r0, r1, n_cols))
    return out


def test_lidar_rects_equal_the_per_primitive_loop():
    """Random primitives from random viewpoints (inside a footprint, beyond the range, across
    the seam), then the current pose of street scenes: the same rectangles."""
    rng = np.random.default_rng(13)
    cases = seams = full_width = empty = 0
    for trial in range(60):
        prims = _random_prims(rng, 30)
        for vp in _rect_viewpoints(rng, prims, far=-150.0):
            cols = int(rng.integers(8, 2500))
            got = R.lidar_rects(prims, vp, cols)
            assert got == _lidar_rects_reference(prims, vp, cols)
            cases += 1
            full_width += sum(len(r) == 1 and r[0][2:] == (0, cols) for r in got)
    for index in range(4):
        scene = LA.generate_scene(LA.frame_rng(3, index))
        vp = scene.drive[0]
        got = R.lidar_rects(scene.lidar_prims, vp)
        assert got == _lidar_rects_reference(scene.lidar_prims, vp, R.LIDAR_COLS)
        seams += sum(len(r) == 2 for r in got)
        full_width += sum(len(r) == 1 and r[0][2:] == (0, R.LIDAR_COLS) for r in got)
        empty += sum(not r for r in got)
    assert cases == 240 and seams > 0 and full_width > 0 and empty > 0


def _sensor_rects_reference(prims, viewpoint, rows, cols, keep=None):
    """The per-primitive loop ``visibility.sensor_rects`` replaced (Python floats, ``math``)."""
    lo, hi = prims.aabb()
    vx, vy, vz = (float(v) for v in viewpoint)
    t0 = float(V.SENSOR_TAN[0])
    step = float((V.SENSOR_TAN[0] - V.SENSOR_TAN[1]) / (rows - 1))
    keep = [True] * len(prims) if keep is None else np.asarray(keep, bool).tolist()
    out = []
    for (lx, ly, lz), (hx, hy, hz), k in zip(lo.tolist(), hi.tolist(), keep):
        x0, y0, z0 = lx - vx, ly - vy, lz - vz
        x1, y1, z1 = hx - vx, hy - vy, hz - vz
        rmin = math.hypot(max(x0, 0.0, -x1), max(y0, 0.0, -y1))
        rmax = max(math.hypot(x, y) for x in (x0, x1) for y in (y0, y1))
        if not k or rmin > V.SENSOR_RANGE:
            out.append([])
            continue
        if rmin < 1e-6:
            tan_hi = math.inf if z1 > 0 else z1 / rmax
            tan_lo = -math.inf if z0 < 0 else z0 / rmax
        else:
            tan_hi = z1 / (rmin if z1 > 0 else rmax)
            tan_lo = z0 / (rmin if z0 < 0 else rmax)
        r0 = min(max(math.floor((t0 - tan_hi) / step), 0), rows) if math.isfinite(tan_hi) else 0
        r1 = min(max(math.ceil((t0 - tan_lo) / step) + 1, 0), rows) if math.isfinite(tan_lo) else rows
        if r1 <= r0:
            out.append([])
        elif rmin < 1e-6:
            out.append([(r0, r1, 0, cols)])
        else:
            out.append(R.column_spans(x0, x1, y0, y1, r0, r1, cols))
    return out


def test_sensor_rects_equal_the_per_primitive_loop():
    """Random primitives seen from random viewpoints (some above a primitive, some out of
    range, across the seam), then every pose of street scenes: the same rectangles."""
    rng = np.random.default_rng(11)
    cases = 0
    for trial in range(60):
        prims = _random_prims(rng, 30)
        for vp in _rect_viewpoints(rng, prims, far=-250.0):
            rows, cols = int(rng.integers(2, 120)), int(rng.integers(8, 700))
            keep = rng.random(len(prims)) < 0.8 if trial % 2 else None
            assert V.sensor_rects(prims, vp, rows, cols, keep=keep) == _sensor_rects_reference(prims, vp, rows, cols, keep)
            cases += 1
    seams = full_width = 0
    for index in range(3):
        scene = LA.generate_scene(LA.frame_rng(2, index))
        keep = V.reaches_volume(scene.lidar_prims)
        for vp in scene.drive:
            got = V.sensor_rects(scene.lidar_prims, vp, keep=keep)
            assert got == _sensor_rects_reference(scene.lidar_prims, vp, V.SENSOR_ROWS, V.SENSOR_COLS, keep)
            seams += sum(len(r) == 2 for r in got)
            full_width += sum(len(r) == 1 and r[0][2:] == (0, V.SENSOR_COLS) for r in got)
    assert cases == 240 and seams > 0 and full_width > 0


def test_is_ground_class_equals_isin():
    every = np.arange(256, dtype=np.uint8).reshape(4, 8, 8)                 # every uint8 value
    for lab in (every, every.astype(np.int64), every.T):
        np.testing.assert_array_equal(V.is_ground_class(lab), np.isin(lab, V.GROUND_CLASSES))
    assert V.is_ground_class(every).sum() == len(V.GROUND_CLASSES)


def test_never_observed_matches_reference():
    rng = np.random.default_rng(8)
    lab = np.where(rng.random((10, 9, 8)) < 0.55, rng.integers(1, 20, (10, 9, 8)), 0).astype(np.uint8)
    got = V.never_observed(lab)
    for i, j, k in np.ndindex(*lab.shape):
        ground = [kk for kk in range(8) if lab[i, j, kk] in V.GROUND_CLASSES]
        under = bool(ground) and k < ground[0]
        inner = lab[i, j, k] > 0 and all(
            0 <= a < n and lab[tuple(np.add((i, j, k), off))] > 0 if (a := (i, j, k)[ax] + sgn) is not None else False
            for ax, n in enumerate(lab.shape) for sgn, off in ((-1, np.eye(3, dtype=int)[ax] * -1),
                                                              (1, np.eye(3, dtype=int)[ax])))
        assert got[i, j, k] == (under or inner), (i, j, k)


def test_foliage_penetration_matches_bfs():
    rng = np.random.default_rng(4)
    obs = rng.random((9, 8, 7)) < 0.03
    fol = rng.random((9, 8, 7)) < 0.6
    got = V.penetrate_foliage(obs, fol, 3)
    want = obs.copy()
    frontier = {tuple(v) for v in np.argwhere(obs)}
    for _ in range(3):
        nxt = set()
        for v in frontier:
            for a in range(3):
                for s in (-1, 1):
                    w = list(v)
                    w[a] += s
                    w = tuple(w)
                    if all(0 <= w[i] < obs.shape[i] for i in range(3)) and fol[w] and not want[w]:
                        want[w] = True
                        nxt.add(w)
        frontier = nxt
    np.testing.assert_array_equal(got, want)


def test_road_coordinates_round_trip():
    rng = np.random.default_rng(5)
    for _ in range(5):
        road = sample_road(rng)
        s, d = rng.uniform(-20, 80, 100), rng.uniform(-20, 20, 100)
        xy = road.point(s, d)
        s2, d2 = road.to_sd(xy[:, 0], xy[:, 1])
        np.testing.assert_allclose(s2, s, atol=1e-6)
        np.testing.assert_allclose(d2, d, atol=1e-6)


def test_camera_rays_follow_the_full_p2():
    cam = S.CAMERAS["03"]
    origin, dirs, z0 = R.camera_rays(cam.P2, cam.Tr, *cam.size)
    for (v, u), s in (((10, 20), 7.0), ((300, 1100), 30.0)):
        p = origin + s * dirs[v, u].astype(np.float64)
        h = cam.P2 @ (cam.Tr @ np.r_[p, 1.0])
        np.testing.assert_allclose(h[:2] / h[2], (u, v), atol=1e-3)
        np.testing.assert_allclose((cam.Tr @ np.r_[p, 1.0])[2], z0 + s, atol=1e-4)
    assert np.linalg.norm(origin - np.linalg.inv(cam.Tr)[:3, 3]) > 0.05       # cam-2 is not at the Tr origin


def _inside_unit_reference(kind, q, grow):
    """inside_unit as it was before it took one axis at a time, kept verbatim as the reference."""
    g = 1.0 + np.asarray(grow)
    if kind == 0:
        return (np.abs(q) <= g).all(axis=-1)
    if kind == 1:
        return ((q[..., 0] / g[0]) ** 2 + (q[..., 1] / g[1]) ** 2 <= 1.0) & (np.abs(q[..., 2]) <= g[2])
    return ((q / g) ** 2).sum(axis=-1) <= 1.0


def test_inside_unit_by_axis_equals_the_stacked_form():
    rng = np.random.default_rng(12)
    for case in range(300):
        q = rng.normal(0, 0.8, tuple(int(n) for n in rng.integers(1, 9, 3)) + (3,))
        g = rng.uniform(0, 0.5, 3)
        on = rng.random(q.shape[:-1]) < 0.3                            # points on the grown boundary
        q[..., case % 3] = np.where(on, (1 + g[case % 3]) * np.sign(q[..., case % 3]), q[..., case % 3])
        for kind in range(3):
            want = _inside_unit_reference(kind, q, g)
            assert 0 < want.sum() < want.size or want.size < 8
            np.testing.assert_array_equal(V.inside_unit(kind, q, g), want)
            np.testing.assert_array_equal(V.inside_unit_xyz(kind, q[..., 0], q[..., 1], q[..., 2], g), want)
