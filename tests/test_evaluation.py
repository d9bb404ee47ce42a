"""Evaluation: confusion matrix vs a per-voxel loop, hand-computed scores (255, .invalid,
out-of-FoV voxels), semantic-kitti-api's formulas, the prediction tree."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ocsop_lite import classes, evaluation as ev, geometry
from ocsop_lite import prediction_tree as pt
from ocsop_lite.config import FULL_DIMS
from ocsop_lite.data import semantic_kitti as sk
from ocsop_lite.errors import DataFormatError

NAN = float("nan")


# --------------------------------------------------------------------------- helpers
def api_scores(pred, target):
    """semantic-kitti-api evaluate_completion.py + np_ioueval.py, re-typed independently:
    np.add.at confusion (rows pred, cols gt), union + 1e-15, mean over classes 1..19,
    precision/recall/completion from the same matrix. Inputs already masked (1-D)."""
    conf = np.zeros((20, 20), dtype=np.int64)
    np.add.at(conf, (pred.reshape(-1), target.reshape(-1)), 1)
    tp = np.diag(conf)
    fp = conf.sum(axis=1) - tp
    fn = conf.sum(axis=0) - tp
    iou = tp / (tp + fp + fn + 1e-15)
    eps = np.finfo(np.float32).eps
    return {
        "miou": 100 * iou[1:].mean(), "per_class": 100 * iou[1:],
        "precision": 100 * conf[1:, 1:].sum() / (conf[1:, :].sum() + eps),
        "recall": 100 * conf[1:, 1:].sum() / (conf[:, 1:].sum() + eps),
        "iou": 100 * conf[1:, 1:].sum() / (conf.sum() - conf[0, 0]),
    }


def random_volumes(rng, shape, p_ignore=0.2, p_empty=0.5):
    target = rng.integers(1, 20, size=shape)
    target[rng.random(shape) < p_empty] = 0
    target[rng.random(shape) < p_ignore] = 255
    pred = np.where(rng.random(shape) < 0.6, target, rng.integers(0, 20, size=shape))
    pred[target == 255] = rng.integers(0, 20, size=int((target == 255).sum()))
    return pred, target


# --------------------------------------------------------------------------- confusion matrix
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_confusion_matches_per_voxel_loop(seed):
    rng = np.random.default_rng(seed)
    pred, target = random_volumes(rng, (9, 7, 5))
    mask = rng.random(target.shape) < 0.7
    for m in (None, mask):
        fast = ev.confusion_matrix(pred, target, m)
        slow = ev.confusion_matrix_reference(pred, target, m)
        np.testing.assert_array_equal(fast, slow)
    assert fast.sum() == ((target != 255) & mask).sum()


def test_confusion_accepts_torch_and_batches():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(3)
    pred, target = random_volumes(rng, (2, 6, 6, 4))
    m = ev.SSCMetrics()
    m.add(torch.from_numpy(pred), torch.from_numpy(target))
    np.testing.assert_array_equal(m.conf, ev.confusion_matrix_reference(pred, target))
    assert m.n_frames == 2


# --------------------------------------------------------------------------- hand-computed scores
def test_hand_computed_scores():
    #                 0  1  2  3  4    5  6  7
    target = np.array([0, 1, 1, 9, 255, 0, 9, 1]).reshape(2, 2, 2)
    pred = np.array([0, 1, 9, 9, 1, 1, 0, 0]).reshape(2, 2, 2)
    fov = np.array([1, 1, 1, 0, 1, 1, 0, 1], dtype=bool).reshape(2, 2, 2)
    m = ev.SSCMetrics()
    m.add(pred, target, mask=fov)
    r = m.compute()
    a, f = r["all"], r["fov"]
    # all: car TP 1 FP 1 FN 2 -> 1/4; road TP 1 FP 1 FN 1 -> 1/3
    assert a["per_class"]["car"] == pytest.approx(25.0)
    assert a["per_class"]["road"] == pytest.approx(100 / 3)
    assert math.isnan(a["per_class"]["truck"])            # no GT, no prediction
    assert a["miou"] == pytest.approx((25 + 100 / 3) / 2)
    assert a["miou_obj"] == pytest.approx(25.0)
    assert a["miou_bg"] == pytest.approx(100 / 3)
    # occupancy: predicted occupied 4, GT occupied 5, both 3
    assert a["precision"] == pytest.approx(75.0)
    assert a["recall"] == pytest.approx(60.0)
    assert a["iou"] == pytest.approx(50.0)
    assert a["n_voxels"] == 7
    # FoV (voxels 0, 1, 2, 5, 7): car TP 1 FP 1 FN 2 -> 25; road TP 0 FP 1 -> 0
    assert f["per_class"]["car"] == pytest.approx(25.0)
    assert f["per_class"]["road"] == pytest.approx(0.0)
    assert f["miou"] == pytest.approx(12.5)
    assert (f["precision"], f["recall"], f["iou"]) == pytest.approx((200 / 3, 200 / 3, 50.0))
    assert f["n_voxels"] == 5
    # the API's convention: absent classes score 0 and count in the mean over 19
    z = ev.metrics_from_confusion(m.conf, absent="zero")
    assert z["per_class"]["truck"] == 0.0
    assert z["miou"] == pytest.approx((25 + 100 / 3) / 19)
    assert z["miou_obj"] == pytest.approx(25 / 8)
    assert z["miou_bg"] == pytest.approx(100 / 3 / 11)


@pytest.mark.parametrize("seed", [0, 1])
def test_matches_semantic_kitti_api_formulas(seed):
    rng = np.random.default_rng(seed)
    pred, target = random_volumes(rng, (16, 16, 4))
    keep = target != 255
    ref = api_scores(pred[keep], target[keep])
    for absent in ("nan", "zero"):      # every class present: both conventions agree
        got = ev.metrics_from_confusion(ev.confusion_matrix(pred, target), absent=absent)
        for k in ("miou", "precision", "recall", "iou"):
            assert got[k] == pytest.approx(ref[k], rel=1e-6)
        np.testing.assert_allclose([got["per_class"][n] for n in classes.CLASS_NAMES[1:]],
                                   ref["per_class"], rtol=1e-9)
    # with classes missing from both, absent="zero" is the API exactly
    pred2, target2 = pred.copy(), target.copy()
    for c in (3, 8, 12):
        pred2[pred2 == c] = 0
        target2[target2 == c] = 0
    keep = target2 != 255
    ref = api_scores(pred2[keep], target2[keep])
    z = ev.metrics_from_confusion(ev.confusion_matrix(pred2, target2), absent="zero")
    n = ev.metrics_from_confusion(ev.confusion_matrix(pred2, target2), absent="nan")
    assert z["miou"] == pytest.approx(ref["miou"], rel=1e-9)
    present = [v for v in ref["per_class"][[c - 1 for c in range(1, 20) if c not in (3, 8, 12)]]]
    assert n["miou"] == pytest.approx(np.mean(present), rel=1e-9)
    assert all(math.isnan(n["per_class"][classes.CLASS_NAMES[c]]) for c in (3, 8, 12))


def test_degenerate_denominators():
    target = np.zeros((2, 2, 2), dtype=np.int64)
    pred = np.zeros_like(target)
    r = ev.metrics_from_confusion(ev.confusion_matrix(pred, target))
    assert math.isnan(r["iou"]) and math.isnan(r["precision"]) and math.isnan(r["miou"])
    z = ev.metrics_from_confusion(ev.confusion_matrix(pred, target), absent="zero")
    assert z["precision"] == 0.0 and z["miou"] == 0.0


def test_bad_tensors_are_named():
    t = np.zeros((4, 4, 4), dtype=np.int64)
    with pytest.raises(ValueError, match="shape"):
        ev.confusion_matrix(np.zeros((4, 4, 2), dtype=np.int64), t)
    p = t.copy()
    p[0, 0, 0] = 255                                 # unknown prediction on an evaluated voxel
    with pytest.raises(ValueError, match="outside 0..19"):
        ev.confusion_matrix(p, t)
    t2 = t.copy()
    t2[0, 0, 0] = 255                                # ... but fine where ignored
    assert ev.confusion_matrix(p, t2).sum() == 63
    with pytest.raises(ValueError, match="integer"):
        ev.confusion_matrix(np.zeros((4, 4, 4)), t)
    m = ev.SSCMetrics()
    m.add(t, t, mask=np.ones(t.shape, bool))
    with pytest.raises(ValueError, match="mask"):
        m.add(t, t)


# --------------------------------------------------------------------------- label volumes
def test_upsample_labels_nearest():
    rng = np.random.default_rng(0)
    small = rng.integers(0, 20, size=(4, 3, 2)).astype(np.uint8)
    up = ev.upsample_labels(small, 4)
    assert up.shape == (16, 12, 8) and up.dtype == np.uint8
    for idx in np.ndindex(up.shape):                 # fine voxel -> coarse voxel idx // f
        assert up[idx] == small[idx[0] // 4, idx[1] // 4, idx[2] // 4]
    # the inverse of MonoScene's majority downsampling on block-constant volumes
    np.testing.assert_array_equal(geometry.downsample_labels(up, 4), small)
    with pytest.raises(ValueError):
        ev.upsample_labels(small, 0)


def test_write_prediction_tree_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    vol = ev.upsample_labels(rng.integers(0, 20, size=(64, 64, 8)).astype(np.uint8), 4)
    path = pt.write_prediction(tmp_path, "08", "000005", vol)
    assert path == tmp_path / "sequences" / "08" / "predictions" / "000005.label"
    raw = np.fromfile(path, dtype="<u2").reshape(FULL_DIMS)
    np.testing.assert_array_equal(raw, classes.to_raw(vol))
    np.testing.assert_array_equal(classes.to_learning(raw), vol)
    assert not list(path.parent.glob(".*tmp"))       # atomic: no temp file left behind
    with pytest.raises(ValueError, match="256"):
        pt.write_prediction(tmp_path, "08", "000010", vol[:64, :64, :8])


# --------------------------------------------------------------------------- trees
P2 = np.array([[707.0912, 0.0, 601.8873, 46.88783], [0.0, 707.0912, 183.1104, 0.1178601],
               [0.0, 0.0, 1.0, 0.006203223]])
TR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27], [0.0, 0.0, 0.0, 1.0]])


def write_calib(root, seq):
    sk.write_calib(sk.frame_paths(root, seq, "000000")["calib"],
                   {"P0": P2, "P1": P2, "P2": P2, "P3": P2, "Tr": TR})


def test_tree_hand_computed_with_invalid_and_fov(tmp_path):
    gt, pr = tmp_path / "gt", tmp_path / "pred"
    write_calib(gt, "08")
    fov = geometry.fov_mask(TR, P2[:, :3])
    inside = np.argwhere(fov)
    outside = np.argwhere(~fov)
    v_in = [tuple(inside[i]) for i in (0, 100, 200, 300, 400, 500)]
    v_out = [tuple(outside[i]) for i in (0, 100)]
    label = np.full(FULL_DIMS, 52, dtype=np.uint16)  # other-structure -> 255: ignored
    pred = np.zeros(FULL_DIMS, dtype=np.uint16)
    invalid = np.zeros(FULL_DIMS, dtype=bool)
    #          voxel       gt raw  pred raw  : meaning
    cases = [(v_in[0], 10, 10),     # car TP (FoV)
             (v_out[0], 10, 40),    # car FN, road FP (outside the FoV)
             (v_in[1], 40, 40),     # road TP (FoV)
             (v_in[2], 0, 10),      # car FP, occupancy FP (FoV)
             (v_in[3], 40, 0),      # road FN, occupancy FN (FoV)
             (v_in[4], 10, 10),     # car, but .invalid -> ignored
             (v_out[1], 252, 10),   # moving-car = car: TP (outside the FoV)
             (v_in[5], 0, 0)]       # empty TN (FoV)
    for v, g, p in cases:
        label[v], pred[v] = g, p
    invalid[v_in[4]] = True
    pred[label == 52] = 18                            # predictions on ignored voxels do not count
    p = sk.frame_paths(gt, "08", "000000")
    sk.write_label(p["label"], label)
    sk.write_bits(p["invalid"], invalid)
    sk.write_label(sk.prediction_path(pr, "08", "000000"), pred)
    r = pt.evaluate_tree(pr, gt)
    a, f = r["all"], r["fov"]
    assert r["n_frames"] == 1 and r["sequences"] == ["08"]
    assert a["n_voxels"] == 7 and f["n_voxels"] == 5
    assert a["per_class"]["car"] == pytest.approx(50.0)          # TP 2, FP 1, FN 1
    assert a["per_class"]["road"] == pytest.approx(100 / 3)      # TP 1, FP 1, FN 1
    assert a["per_class"]["truck"] is not None and math.isnan(a["per_class"]["truck"])
    assert (a["precision"], a["recall"], a["iou"]) == pytest.approx((80.0, 80.0, 200 / 3))
    assert (a["miou"], a["miou_obj"], a["miou_bg"]) == pytest.approx(((50 + 100 / 3) / 2, 50.0, 100 / 3))
    assert f["per_class"]["car"] == pytest.approx(50.0)          # TP 1, FP 1
    assert f["per_class"]["road"] == pytest.approx(50.0)         # TP 1, FN 1
    assert (f["precision"], f["recall"], f["iou"]) == pytest.approx((200 / 3, 200 / 3, 50.0))
    # a prediction with a raw id that is no class, on an evaluated voxel: an error naming the file
    pred[v_in[5]] = 52
    sk.write_label(sk.prediction_path(pr, "08", "000000"), pred)
    with pytest.raises(DataFormatError, match=r"000000\.label.*e\.g\. 52"):
        pt.evaluate_tree(pr, gt)


def make_tree(root, seqs_frames, rng):
    raws = np.array([0, 0, 0, 10, 11, 13, 15, 16, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 52,
                     60, 70, 71, 72, 80, 81, 99, 252, 253, 254, 255, 256, 257, 258, 259, 1])
    for seq, frames in seqs_frames.items():
        write_calib(root, seq)
        for fr in frames:
            p = sk.frame_paths(root, seq, fr)
            sk.write_label(p["label"], raws[rng.integers(0, len(raws), size=FULL_DIMS)].astype(np.uint16))
            sk.write_bits(p["invalid"], rng.random(FULL_DIMS) < 0.3)


def copy_as_predictions(gt, pred_root, seq, frames):
    for fr in frames:
        raw = sk.read_label(sk.frame_paths(gt, seq, fr)["label"])
        sk.write_label(sk.prediction_path(pred_root, seq, fr), raw)


def test_tree_of_ground_truth_copies_scores_100(tmp_path):
    rng = np.random.default_rng(0)
    gt, pr = tmp_path / "gt", tmp_path / "pred"
    make_tree(gt, {"08": ["000000", "000005"], "00": ["000000"]}, rng)
    copy_as_predictions(gt, pr, "08", ["000000", "000005"])
    for absent in ("nan", "zero"):
        r = pt.evaluate_tree(pr, gt, absent=absent)        # default: sequences present in PRED
        assert r["sequences"] == ["08"] and r["n_frames"] == 2
        for block in (r["all"], r["fov"]):
            assert all(block[k] == pytest.approx(100.0) for k in ev.METRIC_KEYS)
            assert all(v == pytest.approx(100.0) for v in block["per_class"].values())
    with pytest.raises(DataFormatError, match=r"00/predictions/000000\.label.*missing"):
        pt.evaluate_tree(pr, gt, ["08", "00"])


def test_missing_and_wrong_sized_predictions(tmp_path):
    rng = np.random.default_rng(1)
    gt, pr = tmp_path / "gt", tmp_path / "pred"
    make_tree(gt, {"08": ["000000", "000005", "000010"]}, rng)
    copy_as_predictions(gt, pr, "08", ["000000", "000010"])
    with pytest.raises(DataFormatError, match=r"08/predictions/000005\.label: missing"):
        pt.evaluate_tree(pr, gt)
    copy_as_predictions(gt, pr, "08", ["000005"])
    bad = sk.prediction_path(pr, "08", "000010")
    bad.write_bytes(bad.read_bytes()[:-2])
    with pytest.raises(DataFormatError, match=r"000010\.label: has 4194302 bytes, expected 4194304"):
        pt.evaluate_tree(pr, gt)
    with pytest.raises(DataFormatError, match="sequences"):
        pt.evaluate_tree(tmp_path / "nothing", gt)
    bad.unlink()
    copy_as_predictions(gt, pr, "08", ["000010"])
    assert pt.evaluate_tree(pr, gt, fov=False)["fov"] is None


def test_official_tree_without_calib_and_invalid(tmp_path):
    """SemanticKITTI's voxel download has no calib.txt: score the whole volume, no FoV block,
    and say so; a frame without .invalid is scored on every voxel."""
    rng = np.random.default_rng(2)
    gt, pr = tmp_path / "gt", tmp_path / "pred"
    make_tree(gt, {"08": ["000000", "000005"]}, rng)
    copy_as_predictions(gt, pr, "08", ["000000", "000005"])
    with_calib = pt.evaluate_tree(pr, gt)
    assert with_calib["fov"] is not None and with_calib["fov_note"] is None and with_calib["n_invalid"] == 2
    sk.frame_paths(gt, "08", "000000")["calib"].unlink()
    r = pt.evaluate_tree(pr, gt)
    assert r["fov"] is None and "no calib.txt for sequence 08" in r["fov_note"]
    assert r["all"] == with_calib["all"]                  # the whole-volume scores do not need the calib
    # without .invalid, the frame's voxels count: compare with a hand-built confusion matrix
    sk.frame_paths(gt, "08", "000005")["invalid"].unlink()
    pred_a = sk.read_label(sk.prediction_path(pr, "08", "000000"))
    wrong = (classes.to_learning(pred_a).astype(np.int64) % 19 + 1).astype(np.uint8)   # ids 1..19, mostly wrong
    sk.write_prediction(pr, "08", "000005", wrong)
    r2 = pt.evaluate_tree(pr, gt)
    assert r2["n_invalid"] == 1
    conf = np.zeros((20, 20), dtype=np.int64)
    for frame, masked in (("000000", True), ("000005", False)):
        p = sk.frame_paths(gt, "08", frame)
        target = classes.to_learning(sk.read_label(p["label"]))
        if masked:
            target[sk.read_bits(p["invalid"])] = 255
        pred = classes.to_learning(sk.read_label(sk.prediction_path(pr, "08", frame)))
        conf += ev.confusion_matrix(pred, target)
    assert r2["all"] == ev.metrics_from_confusion(conf)


def test_jsonable_nan_is_null():
    import json

    out = json.dumps(ev.to_jsonable({"a": NAN, "b": [np.float32(1.5), np.int64(2)]}), allow_nan=False)
    assert out == '{"a": null, "b": [1.5, 2]}'


@pytest.mark.parametrize("seed", range(6))
def test_class_argmax_equals_torch_argmax(seed):
    """inference.class_argmax (a running maximum over the classes) against torch.argmax(1)
    on random shapes and dtypes: continuous scores, integer scores (many ties: the first
    largest wins), infinities, a NaN (argmax takes it as the largest), one class."""
    import torch

    from ocsop_lite.inference import class_argmax

    g = torch.Generator().manual_seed(seed)
    B, K = 1 + seed % 2, (20, 3, 7, 1, 20, 5)[seed]
    shape = (B, K) + tuple(int(s) for s in torch.randint(1, 9, (3,), generator=g))
    cont = torch.randn(shape, generator=g)
    ties = torch.randint(0, 3, shape, generator=g).float()
    infs = ties.clone()
    infs[torch.rand(shape, generator=g) < 0.2] = float("inf")
    infs[torch.rand(shape, generator=g) < 0.2] = -float("inf")
    nan = cont.clone()
    nan.view(-1)[int(torch.randint(0, nan.numel(), (1,), generator=g))] = float("nan")
    for x in (cont, ties, infs, nan, ties.bfloat16(), cont.double()):
        got = class_argmax(x)
        assert got.dtype == torch.long and got.shape == x.argmax(1).shape
        assert torch.equal(got, x.argmax(1)), (seed, x.dtype)
