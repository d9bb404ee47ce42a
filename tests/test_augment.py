"""The left-right flip (data/augment.py): a flipped frame's voxels project onto the flipped image
exactly as the original's do onto the original; lifted features, boxes and labels mirror."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ocsop_lite import geometry
from ocsop_lite.config import get_config
from ocsop_lite.data import augment as A
from ocsop_lite.data import dataset as D
from ocsop_lite.model import lifting as L
from ocsop_lite.testing import kitti_calib

torch.set_num_threads(1)
CFG = get_config("lite")


def _item(tiny_root):
    ds = D.SemanticKITTIDataset(tiny_root, CFG, split="val")
    return ds[0]


def test_flip_calibration_against_per_point_projection():
    """Reference: project each point with the pinhole formula by hand; its mirror (x, -y, z)
    through the flipped calibration lands at ((W - 1) - u, v) with the same depth."""
    K, T = kitti_calib()
    W = CFG.image.crop_w
    K2, T2 = A.flip_calibration(K, T, W)
    assert np.allclose(T2[:3, :3] @ T2[:3, :3].T, np.eye(3), atol=1e-9)          # still a rotation
    assert np.linalg.det(T2[:3, :3]) == pytest.approx(np.linalg.det(T[:3, :3]), abs=1e-9)
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(2, 52, 200), rng.uniform(-25, 25, 200), rng.uniform(-2, 4, 200)]
    for p in pts:
        c = T[:3, :3] @ p + T[:3, 3]
        u, v = K[0, 0] * c[0] / c[2] + K[0, 1] * c[1] / c[2] + K[0, 2], K[1, 1] * c[1] / c[2] + K[1, 2]
        q = np.array([p[0], -p[1], p[2]])
        c2 = T2[:3, :3] @ q + T2[:3, 3]
        u2, v2 = K2[0, 0] * c2[0] / c2[2] + K2[0, 1] * c2[1] / c2[2] + K2[0, 2], K2[1, 1] * c2[1] / c2[2] + K2[1, 2]
        assert c2[2] == pytest.approx(c[2], abs=1e-9)
        assert u2 == pytest.approx((W - 1) - u, abs=1e-7) and v2 == pytest.approx(v, abs=1e-7)


def test_flipped_voxels_project_onto_flipped_image(tiny_root):
    it = _item(tiny_root)
    f = A.flip_item(it, CFG)
    W = CFG.image.crop_w
    X, Y, Z = CFG.grid.lift_dims
    uv = it["proj_uv"].double().view(X, Y, Z, 2)                                   # (X', Y', Z', 2)
    uv_f = f["proj_uv"].double().view(X, Y, Z, 2).flip(1)                          # voxel j <- Y - 1 - j
    torch.testing.assert_close(uv_f[..., 0], (W - 1) - uv[..., 0], rtol=1e-6, atol=2e-3)   # float32 pixels
    torch.testing.assert_close(uv_f[..., 1], uv[..., 1], rtol=1e-6, atol=2e-3)
    torch.testing.assert_close(f["proj_depth"].view(X, Y, Z).flip(1), it["proj_depth"].view(X, Y, Z),
                               rtol=1e-5, atol=1e-4)
    assert torch.equal(f["fov_mask"].view(X, Y, Z).flip(1), it["fov_mask"].view(X, Y, Z))
    assert torch.equal(f["fov_mask_out"].flip(1), it["fov_mask_out"])
    assert torch.equal(f["target"].flip(1), it["target"])                         # labels mirror along Y
    assert torch.equal(f["img"].flip(-1), it["img"]) and torch.equal(f["depth"].flip(-1), it["depth"])
    assert f["meta"]["flipped"] is True and "flipped" not in it["meta"]           # input untouched


def test_lifted_features_mirror(tiny_root):
    """The package's lifting of the flipped image through the flipped projection is the
    original's F3D mirrored along Y (random features and depth distributions, two scales)."""
    it = _item(tiny_root)
    f = A.flip_item(it, CFG)
    g = torch.Generator().manual_seed(3)
    h, w = CFG.image.input_hw
    sizes = ((h // 4, w // 4), (h // 8, w // 8))
    feats = [torch.randn(1, 3, a, b, generator=g, dtype=torch.float64) for a, b in sizes]
    probs = [torch.softmax(torch.randn(1, 8, a, b, generator=g, dtype=torch.float64), 1) for a, b in sizes]
    kw = dict(dims=CFG.grid.lift_dims, img_w=CFG.image.crop_w, img_h=CFG.image.crop_h, d_min=2.0, d_max=52.0)

    def lift(x, fs, ps):
        return L.lift_features(fs, ps, proj_uv=x["proj_uv"][None].double(), proj_depth=x["proj_depth"][None].double(),
                               fov_mask=x["fov_mask"][None], **kw)                # (1, C, X', Y', Z')

    ref = lift(it, feats, probs)
    got = lift(f, [t.flip(-1) for t in feats], [t.flip(-1) for t in probs])
    assert ref.abs().sum() > 0
    torch.testing.assert_close(got.flip(3), ref, rtol=0, atol=1e-5)


def test_box_corners_mirror():
    rng = np.random.default_rng(1)
    boxes = np.c_[rng.uniform(5, 50, 6), rng.uniform(-20, 20, 6), rng.uniform(-1.5, 0, 6),
                  rng.uniform(0.5, 5, 6), rng.uniform(0.5, 2, 6), rng.uniform(1, 2, 6), rng.uniform(-3, 3, 6)]
    fb = A.flip_boxes(torch.from_numpy(boxes)).numpy()
    c, cf = geometry.box_corners(boxes), geometry.box_corners(fb)                  # (N, 8, 3)
    mirrored = c * np.array([1.0, -1.0, 1.0])
    for a, b in zip(mirrored, cf):                                                 # same corner set, other order
        assert np.allclose(np.sort(a.round(9), axis=0), np.sort(b.round(9), axis=0))
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        A.flip_boxes(torch.zeros(3, 6))


def test_flip_twice_is_identity(tiny_root):
    it = _item(tiny_root)
    ff = A.flip_item(A.flip_item(it, CFG), CFG)
    for k in ("img", "depth", "target", "fov_mask", "fov_mask_out", "boxes", "box_labels", "has_depth"):
        assert torch.equal(ff[k], it[k]), k
    for k in ("proj_uv", "proj_depth", "K", "T_velo_2_cam"):
        torch.testing.assert_close(ff[k], it[k], rtol=1e-6, atol=1e-4)
    assert ff["meta"]["flipped"] is False


def test_augment_batch_rule(tiny_root):
    it = _item(tiny_root)
    batch = D.collate([it, it, it, it])
    never = dataclasses.replace(CFG, train=dataclasses.replace(CFG.train, flip=0.0))
    always = dataclasses.replace(CFG, train=dataclasses.replace(CFG.train, flip=1.0))
    assert A.augment_batch(batch, never, np.random.default_rng(0)) is batch
    out = A.augment_batch(batch, always, np.random.default_rng(0))
    assert torch.equal(out["img"], batch["img"].flip(-1)) and all(m["flipped"] for m in out["meta"])
    half = [A.augment_batch(batch, CFG, np.random.default_rng(s)) for s in (7, 7)]
    assert [m.get("flipped", False) for m in half[0]["meta"]] == [m.get("flipped", False) for m in half[1]["meta"]]
    draws = np.random.default_rng(7).random(4) < CFG.train.flip                     # the rule: one draw per frame
    assert [m.get("flipped", False) for m in half[0]["meta"]] == list(draws)
    for b, d in enumerate(draws):
        want = batch["target"][b].flip(1) if d else batch["target"][b]
        assert torch.equal(half[0]["target"][b], want)


def test_unknown_key_is_refused(tiny_root):
    it = dict(_item(tiny_root), extra=torch.zeros(3))
    with pytest.raises(KeyError, match="extra"):
        A.flip_item(it, CFG)
