"""The synthetic stream (data/synthetic/stream.py) and training.batches' loaders.

The streamed lite item is compared with the same scene written by ``write_frame`` and read by
``SemanticKITTIDataset``; its fast pieces are compared with the slow, obviously correct
functions they replace; determinism, worker-independence and resumption of the batches are
checked on a few frames.  Nothing here is timed.
"""
from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
import torch

from ocsop_lite import geometry, training
from ocsop_lite.config import get_config
from ocsop_lite.data import dataset as D
from ocsop_lite.data import semantic_kitti as sk
from ocsop_lite.data.synthetic import stream as S
from ocsop_lite.data.synthetic import visibility as V
from ocsop_lite.data.synthetic.writer import VAL_INDEX_OFFSET, FrameSpec, write_frame
from ocsop_lite.errors import UserError

torch.set_num_threads(1)
CFG = get_config("lite")


# --------------------------------------------------------------------------- the pieces vs references
def test_fast_downsample_equals_monoscene_rule():
    rng = np.random.default_rng(0)
    vol = np.zeros((32, 24, 16), np.uint8)
    blocks = rng.integers(0, 6, (8, 6, 4))                 # per block: one kind of content
    ids = np.array([0, 9, 13, 15, 255, 1], np.uint8)
    for (a, b, c), kind in np.ndenumerate(blocks):
        sl = np.s_[4 * a:4 * a + 4, 4 * b:4 * b + 4, 4 * c:4 * c + 4]
        if kind < 4:                                       # one value
            vol[sl] = ids[rng.integers(len(ids))]
        elif kind == 4:                                    # mixed, including exact ties between classes
            vol[sl] = rng.choice(ids, size=(4, 4, 4))
        else:                                              # nearly empty: 0-4 semantic voxels among 0 / 255
            vol[sl] = rng.choice(np.array([0, 255], np.uint8), size=(4, 4, 4))
            flat = vol[sl].reshape(-1)
            flat[rng.choice(64, rng.integers(0, 5), replace=False)] = 10
            vol[sl] = flat.reshape(4, 4, 4)
    vol[0:4, 0:4, 0:4] = np.repeat([9, 13], 32).reshape(4, 4, 4)     # a 32 / 32 tie: the smaller id
    for f in (1, 2, 4):
        np.testing.assert_array_equal(S.fast_downsample_labels(vol, f), geometry.downsample_labels(vol, f))
    ids = np.r_[np.arange(20), 255].astype(np.uint8)
    for case in range(120):                    # random shapes, value mixes and memory orders
        f = int(rng.choice([2, 4]))
        shape = tuple(int(n) * f for n in rng.integers(1, 5, 3))
        v = rng.choice(rng.choice(ids, size=rng.integers(1, 5)), size=shape).astype(np.uint8)
        if case % 3 == 1:
            v = np.asfortranarray(v)
        elif case % 3 == 2:
            v = np.repeat(v, 2, axis=0)[::2]                                     # a non-contiguous view
            assert not v.flags.c_contiguous
        got = S.fast_downsample_labels(v, f)
        assert got.dtype == np.uint8
        np.testing.assert_array_equal(got, geometry.downsample_labels(v, f))
    assert S.fast_downsample_labels(vol, 4)[0, 0, 0] == 9
    with pytest.raises(ValueError, match="learning ids"):
        S.fast_downsample_labels(np.full((4, 4, 4), 20, np.uint8), 4)
    with pytest.raises(ValueError, match="not divisible"):
        S.fast_downsample_labels(np.zeros((6, 4, 4), np.uint8), 4)


def test_sparse_foliage_equals_dense():
    rng = np.random.default_rng(2)
    for case in range(60):                     # shapes down to one voxel thick: the border is the grid's edge
        shape = (9, 7, 5) if case < 3 else tuple(int(n) for n in rng.integers(1, 9, 3))
        obs = rng.random(shape) < (0.1 if case < 3 else rng.random())
        fol = rng.random(shape) < (0.5 if case < 3 else rng.random())
        for steps in (0, 1, 3, 6):
            got = S.penetrate_foliage_at(obs, np.flatnonzero(fol), steps)
            np.testing.assert_array_equal(got, V.penetrate_foliage(obs, fol, steps))
            assert got.shape == shape and not np.shares_memory(got, obs)
    obs = rng.random((6, 5, 4)) < 0.3
    np.testing.assert_array_equal(S.penetrate_foliage_at(obs, np.zeros(0, np.int64), 3), obs)   # no foliage
    np.testing.assert_array_equal(V.penetrate_foliage(obs, np.zeros_like(obs), 3), obs)
    assert not V.never_observed(np.zeros((6, 5, 4), np.uint8)).any()       # an empty grid hides nothing


def test_render_projection_is_cv2_area_geometry():
    """Render pixel (i, j) looks through the crop point that cv2's area resize averages around:
    a linear ramp resized to the render grid has the value ((i + 1/2) sx / q - 1/2) there, and
    the render projection maps a 3D point to the pixel that formula sends to its crop pixel."""
    import cv2

    from ocsop_lite.data.synthetic.cameras import camera_for_sequence

    H_in, W_in = CFG.image.input_hw
    sx, sy = CFG.image.crop_w / W_in, CFG.image.crop_h / H_in
    cam = camera_for_sequence("00")
    for q in (1, 2):
        P2r, W, H = S.render_projection(cam.P2, CFG, q)
        assert (W, H) == (W_in * q, H_in * q)
        u, v = np.meshgrid(np.arange(CFG.image.crop_w, dtype=np.float64), np.arange(CFG.image.crop_h, dtype=np.float64))
        ru = cv2.resize(u, (W, H), interpolation=cv2.INTER_AREA)
        rv = cv2.resize(v, (W, H), interpolation=cv2.INTER_AREA)
        np.testing.assert_allclose(ru[0], (np.arange(W) + 0.5) * sx / q - 0.5, atol=1e-6)
        # rows: 370 / 92 is not an integer; cv2's fractional-area weights put the centroid up to
        # 0.003 crop pixels off the exact one
        np.testing.assert_allclose(rv[:, 0], (np.arange(H) + 0.5) * sy / q - 0.5, atol=5e-3)
        pts = np.random.default_rng(4).uniform((5, -10, -1.5), (40, 10, 2), (50, 3))
        hom = np.c_[geometry.transform_points(cam.Tr, pts), np.ones(50)]
        full = hom @ cam.P2.T
        rend = hom @ P2r.T
        uc, vc = full[:, 0] / full[:, 2], full[:, 1] / full[:, 2]
        ur, vr = rend[:, 0] / rend[:, 2], rend[:, 1] / rend[:, 2]
        np.testing.assert_allclose(uc, (ur + 0.5) * sx / q - 0.5, atol=1e-9)
        np.testing.assert_allclose(vc, (vr + 0.5) * sy / q - 0.5, atol=1e-9)


# --------------------------------------------------------------------------- the streamed item vs the on-disk frame
FRAMES = (0, 3)        # cameras of sequences 00 and 03 (two calibrations, two image sizes)


@pytest.fixture(scope="module")
def disk_and_stream(tmp_path_factory):
    out = tmp_path_factory.mktemp("stream_vs_disk")
    stream = S.SyntheticStream(CFG, seed=0)
    pairs = []
    for f in FRAMES:
        seq, cam = S.frame_camera(f)
        sk.write_calib(sk.sequence_dir(out / "semantic_kitti", seq) / "calib.txt", cam.calib_txt())
        write_frame(out, FrameSpec("train", seq, f"{f:06d}", f"{f:06d}", S.STREAM_INDEX_OFFSET + f), seed=0)
        ds = D.SemanticKITTIDataset(out / "semantic_kitti", CFG, split=[seq], frames=[(seq, f"{f:06d}")])
        pairs.append((ds[0], stream.item(f)))
    return pairs


def test_stream_item_has_the_dataset_contract(disk_and_stream):
    for disk, st in disk_and_stream:
        assert list(st) == list(disk)                       # the same keys, in the same order
        for k, v in disk.items():
            if torch.is_tensor(v):
                assert st[k].dtype == v.dtype and st[k].shape == v.shape, k
        assert {k: st["meta"][k] for k in ("sequence", "image_size")} == {k: disk["meta"][k] for k in ("sequence", "image_size")}
        assert st["meta"]["root"] == "synthetic-stream:seed=0" and st["meta"]["depth_source"] == "render"
        # the camera and its projection arrays: exactly the dataset's
        for k in ("K", "T_velo_2_cam", "proj_uv", "proj_depth", "fov_mask", "fov_mask_out"):
            assert torch.equal(st[k], disk[k]), k


def test_stream_item_matches_the_disk_frame(disk_and_stream):
    """Stated tolerances (stream.py's docstring says why the two differ at all):
    image: mean |difference| <= 8 grey levels, <= 4 after a 5x5 box blur (the disk path averages
    16 rays a pixel, the stream 4: more noise and aliasing survive); depth: the same pixels
    hold a value (>= 98 %), median |difference| <= 5 cm where both do; target: >= 96 % of the
    voxels equal, >= 98 % where both know the voxel, the unknown share within 2 points;
    boxes: every streamed box is a disk box (to 1e-5 m), at most one missing or extra (an
    object on the visible-pixel threshold)."""
    import cv2

    mean, std = (torch.tensor(v).view(3, 1, 1) for v in (CFG.image.mean, CFG.image.std))
    for disk, st in disk_and_stream:
        a, b = ((x["img"] * std + mean).permute(1, 2, 0).numpy() * 255 for x in (disk, st))   # (H, W, 3)
        assert np.abs(a - b).mean() <= 8.0, np.abs(a - b).mean()
        assert np.abs(cv2.blur(a, (5, 5)) - cv2.blur(b, (5, 5))).mean() <= 4.0
        dd, ds_ = disk["depth"].numpy(), st["depth"].numpy()
        assert ((dd > 0) == (ds_ > 0)).mean() >= 0.98
        both = (dd > 0) & (ds_ > 0)
        assert np.median(np.abs(dd - ds_)[both]) <= 0.05
        td, ts = disk["target"].numpy(), st["target"].numpy()
        assert (td == ts).mean() >= 0.96, (td == ts).mean()
        known = (td != 255) & (ts != 255)
        assert (td[known] == ts[known]).mean() >= 0.98, (td[known] == ts[known]).mean()
        assert abs((td == 255).mean() - (ts == 255).mean()) <= 0.02
        bd, bs = disk["boxes"].numpy(), st["boxes"].numpy()
        assert abs(len(bd) - len(bs)) <= 1 and len(bs) > 0
        for box, lab in zip(bs, st["box_labels"].numpy()):
            d = np.abs(bd - box).max(axis=1)
            j = int(np.argmin(d))
            assert d[j] <= 1e-5 and disk["box_labels"][j] == lab


def test_edge_rays_switch_and_the_prefilter():
    """Without the renderer's edge rays (the default at supersample 2) the 2 x 2 render is
    blurred by a Gaussian of PREFILTER_SIGMA render pixels, then area-resized: recomputed here
    from ``frame.render_camera``, the blur makes a difference, and it moves nothing (a one-pixel
    shift of the image is farther from the edge-ray image than the image itself).
    ``train.stream_edge_rays`` gives the edge-ray images byte for byte (docs/ablation/xeon_before_round15's
    training images); at supersample 1 the edge rays are on whatever the switch says; the
    depth, target and boxes do not depend on it."""
    import cv2

    from ocsop_lite.data.synthetic import frame as F
    from ocsop_lite.data.synthetic.cameras import Camera
    from ocsop_lite.data.synthetic.layout import frame_rng, generate_scene

    H_in, W_in = CFG.image.input_hw
    edge_cfg = dataclasses.replace(CFG, train=dataclasses.replace(CFG.train, stream_edge_rays=True))
    for f in (1, 4):
        plain = S.render_item(CFG, 0, f)
        edge = S.render_item(CFG, 0, f, edge_rays=True)
        assert S.render_item(edge_cfg, 0, f)["image"].tobytes() == edge["image"].tobytes()
        for k in ("depth", "labels", "boxes", "box_labels"):
            assert np.asarray(plain[k]).tobytes() == np.asarray(edge[k]).tobytes(), k
        # the rule, recomputed: render at 2 x 2 rays without edge rays, blur, area-resize
        _, cam = S.frame_camera(f)
        rng = frame_rng(0, S.STREAM_INDEX_OFFSET + f)
        scene = generate_scene(rng)
        P2r, Wr, Hr = S.render_projection(cam.P2, CFG, 2)
        raw = F.render_camera(scene, Camera(cam.name, (cam.P[0], cam.P[1], P2r, cam.P[3]), cam.Tr, (Wr, Hr)), rng,
                              edge_rays=False)["image"]                               # (Hr, Wr, 3)
        blurred = cv2.GaussianBlur(raw, (0, 0), 0.6, borderType=cv2.BORDER_REFLECT_101)
        assert plain["image"].tobytes() == cv2.resize(blurred, (W_in, H_in), interpolation=cv2.INTER_AREA).tobytes()
        unblurred = cv2.resize(raw, (W_in, H_in), interpolation=cv2.INTER_AREA)
        assert np.abs(unblurred.astype(np.float32) - plain["image"]).mean() > 0.5
        a, b = plain["image"].astype(np.float32), edge["image"].astype(np.float32)
        assert 0.1 < np.abs(a - b).mean() < 8.0                  # the disk tolerance of the test below
        for shift in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            moved = np.roll(a, shift, axis=(0, 1))[2:-2, 2:-2]
            assert np.abs(moved - b[2:-2, 2:-2]).mean() > np.abs(a - b)[2:-2, 2:-2].mean(), shift
    one = S.render_item(CFG, 0, 1, supersample=1, targets=False)
    assert one["image"].tobytes() == S.render_item(CFG, 0, 1, supersample=1, targets=False, edge_rays=True)["image"].tobytes()
    assert one["image"].tobytes() != S.render_item(CFG, 0, 1, supersample=1, targets=False, edge_rays=False)["image"].tobytes()


# --------------------------------------------------------------------------- determinism, order, workers
def test_same_seed_same_bytes():
    a = S.render_item(CFG, 5, 2, targets=True)
    b = S.SyntheticStream(CFG, seed=5).item(2)          # a new object, the same frame
    again = S.render_item(CFG, 5, 2, targets=True)
    for k in ("image", "depth", "labels", "boxes", "box_labels"):
        assert np.asarray(a[k]).tobytes() == np.asarray(again[k]).tobytes(), k
    assert torch.equal(D.normalise_image(a["image"], CFG), b["img"])
    assert torch.equal(torch.from_numpy(a["labels"].astype(np.int64)), b["target"])
    other = S.render_item(CFG, 6, 2, targets=False)
    assert not np.array_equal(other["image"], a["image"])


def test_frames_of_a_unique_stream_never_repeat_and_avoid_make_data():
    st = S.SyntheticStream(CFG, seed=0, start=7)
    seen = [st.frame_of(k, stage) for stage in (1, 2, 3) for k in range(50)]
    assert len(set(seen)) == len(seen) and st.frame_of(0) == 7
    assert S.STREAM_INDEX_OFFSET > VAL_INDEX_OFFSET * 100              # no RNG index of make-data's frames
    sb = st.step_batches(2, D.collate, stage=1, start_step=0, rank=1, world=2)
    assert sb.items_of(0) == [2, 3] and sb.items_of(1) == [6, 7]       # rank 1 of 2, batch 2
    assert S.SyntheticStream(CFG, seed=0).frame_of(3, 2) == S.STAGE_FRAMES + 3


def test_pool_repeats_its_scenes_in_a_new_order_every_epoch():
    st = S.SyntheticStream(CFG, seed=1, start=10, pool=5)
    e0 = [st.frame_of(k) for k in range(5)]
    e1 = [st.frame_of(k) for k in range(5, 10)]
    assert sorted(e0) == sorted(e1) == list(range(10, 15))
    assert e0 != e1 and len(st) == 5
    assert e0 == [S.SyntheticStream(CFG, seed=1, start=10, pool=5).frame_of(k) for k in range(5)]


def test_reuse_uses_each_new_scene_r_times_per_block():
    st = S.SyntheticStream(CFG, seed=2, reuse=3, block=4)
    for stage in (1, 3):
        base = (stage - 1) * S.STAGE_FRAMES
        for b in range(3):
            frames = [st.frame_of(k, stage) for k in range(12 * b, 12 * b + 12)]
            assert sorted(frames) == [base + 4 * b + i for i in range(4) for _ in range(3)]
    assert [st.frame_of(k) for k in range(12)] != sorted(st.frame_of(k) for k in range(12))   # shuffled
    assert st.cache == 4 and S.SyntheticStream(CFG).cache == 0


def test_the_ring_makes_each_frame_once(monkeypatch):
    made = []
    monkeypatch.setattr(S, "render_item", lambda cfg, seed, frame, **kw: made.append(frame) or _fake_frame(frame))
    st = S.SyntheticStream(CFG, seed=0, reuse=2, block=3)
    items = [st.item(st.frame_of(k)) for k in range(12)]
    assert sorted(made) == list(range(6)) and st.made == 6
    assert all(it["meta"]["frame"] == f"{st.frame_of(k):06d}" for k, it in enumerate(items))


def _fake_frame(frame):
    """render_item's output for the ring test (no rendering: the ring only counts)."""
    from ocsop_lite.data.synthetic.cameras import camera_for_sequence

    H, W = CFG.image.input_hw
    seq, cam = S.frame_camera(frame)
    return dict(image=np.zeros((H, W, 3), np.uint8), depth=np.zeros((H, W), np.float32), sequence=seq,
                camera=camera_for_sequence(seq), index=S.STREAM_INDEX_OFFSET + frame, frame=frame,
                labels=np.zeros(CFG.grid.dims, np.uint8), boxes=np.zeros((0, 7), np.float32),
                box_labels=np.zeros(0, np.int64), timings={})


def _take(it, n):
    out = list(itertools.islice(it, n))
    it.close()
    return out


def _same_batch(a, b):
    assert list(a) == list(b)
    for k in a:
        if torch.is_tensor(a[k]):
            assert torch.equal(a[k], b[k]), k
        elif k != "meta":
            assert all(torch.equal(x, y) for x, y in zip(a[k], b[k])), k
    assert a["meta"] == b["meta"]


def test_workers_give_the_in_process_batches_and_resume():
    st = S.SyntheticStream(CFG, seed=3, targets=False)
    ref = _take(training.batches(st, 1, 0, 2, 0, D.collate), 4)
    two = _take(training.batches(st, 1, 0, 2, 0, D.collate, num_workers=2), 4)
    assert [s for s, _ in ref] == [s for s, _ in two] == [0, 1, 2, 3]
    for (_, a), (_, b) in zip(ref, two):
        _same_batch(a, b)
    assert [b["meta"][0]["frame"] for _, b in ref] == [f"{S.STAGE_FRAMES + k:06d}" for k in range(4)]   # stage 2
    resumed = _take(training.batches(st, 1, 0, 2, 2, D.collate, num_workers=1), 2)
    assert [s for s, _ in resumed] == [2, 3]
    for (_, a), (_, b) in zip(ref[2:], resumed):
        _same_batch(a, b)


class _Frames(torch.utils.data.Dataset):
    """A map-style data set whose item i is known: {"x": tensor(i)}."""

    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {"x": torch.tensor(i)}


def test_on_disk_batches_keep_their_order_with_workers():
    """A step's batch is its slice of the epoch order (as batches always drew them), with or
    without workers, resumed or not."""
    ds, B = _Frames(7), 2
    per_epoch = 7 // B
    want = []
    for step in range(8):
        epoch, within = divmod(step, per_epoch)
        want.append(training.epoch_order(7, 5, 1, epoch)[within * B:(within + 1) * B])
    for workers in (0, 2):
        got = _take(training.batches(ds, B, 5, 1, 0, D.collate, num_workers=workers), 8)
        assert [s for s, _ in got] == list(range(8))
        assert [b["x"].tolist() for _, b in got] == want
    got = _take(training.batches(ds, B, 5, 1, 5, D.collate), 3)
    assert [b["x"].tolist() for _, b in got] == want[5:8]


class _Counting(torch.utils.data.IterableDataset):
    def __init__(self, n):
        self.n = n

    def __iter__(self):
        return ({"x": torch.tensor(i)} for i in range(self.n))


def test_a_plain_iterable_dataset_streams_and_says_when_it_ends():
    got = _take(training.batches(_Counting(10), 2, 0, 1, 1, D.collate), 3)
    assert [(s, b["x"].tolist()) for s, b in got] == [(1, [2, 3]), (2, [4, 5]), (3, [6, 7])]
    with pytest.raises(UserError, match="ended after 5 batches"):
        list(training.batches(_Counting(10), 2, 0, 1, 0, D.collate))
    with pytest.raises(UserError, match="ranks"):
        next(training.batches(_Counting(10), 2, 0, 1, 0, D.collate, rank=0, world=2))


# --------------------------------------------------------------------------- bad input
def test_bad_arguments_say_what_is_wrong():
    with pytest.raises(ValueError, match="seed"):
        S.SyntheticStream(CFG, seed=-1)
    with pytest.raises(ValueError, match="pool"):
        S.SyntheticStream(CFG, pool=0)
    with pytest.raises(ValueError, match="supersample"):
        S.SyntheticStream(CFG, supersample=0)
    with pytest.raises(ValueError, match="pool or reuse"):
        S.SyntheticStream(CFG, pool=4, reuse=2)
    with pytest.raises(ValueError, match="reuse"):
        S.SyntheticStream(CFG, reuse=0)
    with pytest.raises(ValueError, match="sensor rows"):
        S.render_item(CFG, 0, 0, sensor=(1, 512))
    with pytest.raises(ValueError, match="stream frame"):
        S.render_item(CFG, 0, -1)
    with pytest.raises(ValueError, match="stream frame"):
        S.render_item(CFG, 0, 1.5)
    st = S.SyntheticStream(CFG)
    with pytest.raises(ValueError, match="batch_size"):
        st.step_batches(0, D.collate)
    with pytest.raises(ValueError, match="rank 2 must be below world 2"):
        st.step_batches(1, D.collate, rank=2, world=2)
    with pytest.raises(ValueError, match="item"):
        st.frame_of(-3)
    with pytest.raises(ValueError, match="num_workers"):
        next(training.batches(st, 1, 0, 1, 0, D.collate, num_workers=-1))
    with pytest.raises(ValueError, match="batch_size"):
        next(training.batches(_Frames(3), 0, 0, 1, 0, D.collate))


def test_streaming_datasets_for_training():
    ssc, det = S.streaming_datasets(CFG, seed=4)
    assert ssc.targets and not det.targets and ssc.seed == det.seed == 4
    assert S.streaming_datasets(CFG)[0].seed == CFG.train.seed
    ps, pd = S.streaming_datasets(CFG, seed=4, pool=8)
    assert len(ps) == len(pd) == 8 and ps.cache == 8
    rs, rd = S.streaming_datasets(CFG, seed=4, reuse=2)
    assert rs.reuse == rd.reuse == 2 and rs.cache == rs.block
    rs, rd = S.streaming_datasets(CFG, seed=4, reuse=2, det_reuse=4)      # the detection stream's own reuse
    assert rs.reuse == 2 and rd.reuse == 4 and rd.cache == rd.block
    # reuse 4: a block of 64 items uses its 16 new frames 4 times each; the blocks follow each other
    items = [rd.frame_of(k, stage=2) for k in range(2 * 64)]
    first = S.STAGE_FRAMES                                   # stage 2 starts one stage of frames in
    for b in range(2):
        block = items[b * 64:(b + 1) * 64]
        assert sorted(set(block)) == list(range(first + 16 * b, first + 16 * (b + 1)))
        assert all(block.count(f) == 4 for f in set(block))
    with pytest.raises(ValueError, match="reuse"):
        S.streaming_datasets(CFG, seed=4, det_reuse=0)


def test_lite_preset_streams_a_new_ssc_scene_every_step():
    # the demo's and the ablation's data since round 15: a new SSC scene every step, each
    # detection scene twice; --set train.stream_reuse=2 gives docs/ablation/xeon_before_round15's rule back
    from ocsop_lite.experiments import training_sets

    ssc, det = training_sets(CFG, 3, None, None, stream=True)
    assert (ssc.reuse, det.reuse, ssc.targets, det.targets) == (1, 2, True, False)
    old = dataclasses.replace(CFG, train=dataclasses.replace(CFG.train, stream_reuse=2))
    ssc, det = training_sets(old, 3, None, None, stream=True)
    assert (ssc.reuse, det.reuse) == (2, 2)


def test_streamed_runs_make_their_scenes_in_a_worker():
    # the demo and the ablation: a streamed run with num_workers 0 gets one worker; an explicit value stays
    from ocsop_lite.experiments import STREAM_WORKERS, stream_workers

    tc = CFG.train
    assert tc.num_workers == 0 and STREAM_WORKERS == 1
    assert stream_workers(CFG, True).train.num_workers == 1
    assert stream_workers(CFG, False) is CFG
    two = dataclasses.replace(CFG, train=dataclasses.replace(tc, num_workers=2))
    assert stream_workers(two, True).train.num_workers == 2


def test_stream_frames_label_names_both_reuses():
    from ocsop_lite.experiments import stream_frames_label

    tc = CFG.train
    assert stream_frames_label(dataclasses.replace(CFG, train=dataclasses.replace(tc, stream_reuse=1, det_stream_reuse=1))) \
        == "a new scene every step"
    assert stream_frames_label(dataclasses.replace(CFG, train=dataclasses.replace(tc, stream_reuse=2, det_stream_reuse=2))) \
        == "a new scene every 2 steps"
    assert stream_frames_label(dataclasses.replace(CFG, train=dataclasses.replace(tc, stream_reuse=2, det_stream_reuse=4))) \
        == "a new scene every 2 steps (detection stream: every 4 steps)"
