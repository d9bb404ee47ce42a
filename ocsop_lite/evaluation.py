"""Evaluation: semantic scene completion metrics as the official SemanticKITTI script
computes them, restricted to the camera FoV as well.

The paper says (Sec. IV-B, Tables I and II): IoU "focuses solely on the occupancy status",
mIoU is the mean of the per-class IoUs of the 19 semantic classes, "all IoU calculations
exclude the unknown category"; mIoU_obj is the mean over the 8 object classes (car ..
motorcyclist, learning ids 1-8) and, by symmetry, mIoU_bg over the 11 background classes
(road .. traffic-sign, ids 9-19). It does not say more, so we follow semantic-kitti-api's
``evaluate_completion.py`` + ``auxiliary/np_ioueval.py`` (the benchmark server's code):

* raw ids of both ground truth and prediction are mapped with ``learning_map``, where a raw
  id mapping to 0 other than raw 0 becomes 255 ("unlabelled", not "empty");
  ``classes.to_learning`` is exactly that map;
* voxels whose ground truth is 255 or whose ``.invalid`` bit is set are ignored;
* ONE confusion matrix ``conf[pred, gt]`` (20 x 20, rows = prediction, columns = ground
  truth, the API's order) is accumulated over every frame of the split; per-frame scores
  are never averaged;
* per-class IoU_c = TP / (TP + FP + FN) from that matrix, mIoU = mean over classes 1..19;
* completion (geometry): occupied = class != 0, so with ``o = 1:``
  precision = sum(conf[o, o]) / sum(conf[o, :]), recall = sum(conf[o, o]) / sum(conf[:, o]),
  IoU = sum(conf[o, o]) / (sum(conf) - conf[0, 0]).

Where we differ, and why (the API does not say what a 0/0 means):

* A class with neither ground truth nor prediction has IoU 0/0. The API adds 1e-15 to the
  union, so it scores such a class 0 and still averages it into the mean over all 19
  classes (the server does the same). On the real validation split every class is
  present, so this never matters there; on a small synthetic split it would punish a
  model for a class the data does not contain. We chose ``absent="nan"`` by default:
  such a class is reported as NaN (``null`` in JSON, "-" in tables) and left out of the
  means; ``absent="zero"`` reproduces the API exactly. A class the model predicts but the
  ground truth never contains has FP > 0 and IoU 0 either way. Precision / recall /
  completion IoU follow the same rule when their denominator is 0 (the API gives 0 there).
* A prediction voxel whose raw id maps to 255 (e.g. raw 52 "other-structure", or an id the
  yaml does not know) on an evaluated voxel makes the API crash with an IndexError
  (``np.add.at`` into the 20 x 20 matrix). We raise a ``DataFormatError`` naming the file
  and an offending id instead. On ignored voxels anything is allowed, as in the API.
* FoV-restricted metrics (MonoScene reports them on the validation set): the same
  computation over only the voxels whose centre projects into the 1220 x 370 crop with
  z > 0 (``geometry.fov_mask`` with the sequence's calib: K = P2[:3, :3], T = Tr).
* All metrics are returned in percent (as the paper's tables print them).

Detection AP of the object branch lives in ``ocsop_lite/detection_eval.py`` (KITTI AP|R40
in BEV and 3D with the fast rotated IoU of ``model/nms.py``, plus candidate recall).

Shapes: volumes are (X, Y, Z) learning ids, index order of the grid (any equal shapes work,
e.g. (B, X, Y, Z) batches); boxes are LiDAR (N, 7) [x, y, z, l, w, h, yaw].
"""
from __future__ import annotations

import math

import numpy as np

from .classes import BACKGROUND, CLASS_NAMES, FOREGROUND, IGNORE, NUM_CLASSES

METRIC_KEYS = ("iou", "precision", "recall", "miou", "miou_obj", "miou_bg")


def as_numpy(a, name: str) -> np.ndarray:
    if hasattr(a, "detach"):                         # torch tensor, without importing torch
        a = a.detach().cpu().numpy()
    a = np.asarray(a)
    if a.dtype.kind not in "uib":
        raise ValueError(f"{name}: expected an integer array, got dtype {a.dtype}")
    return a


# --------------------------------------------------------------------------- confusion
def confusion_matrix(pred, target, mask=None, *, name: str = "pred") -> np.ndarray:
    """Confusion counts ``conf[p, g]`` (20, 20) int64 over the voxels with ``target != 255``
    (and ``mask`` when given). Rows = prediction, columns = ground truth (the API's order).

    pred: learning ids 0..19 (255 allowed only where ignored); target: 0..19 or 255;
    mask: bool of the same shape, False = not evaluated. Vectorised with one bincount;
    ``confusion_matrix_reference`` is the per-voxel loop it is tested against.
    """
    pred = as_numpy(pred, name)
    target = as_numpy(target, "target")
    if pred.shape != target.shape:
        raise ValueError(f"{name} has shape {pred.shape} but target has {target.shape}")
    keep = target != IGNORE
    if mask is not None:
        mask = np.asarray(mask.detach().cpu().numpy() if hasattr(mask, "detach") else mask)
        if mask.shape != target.shape or mask.dtype != bool:
            raise ValueError(f"mask must be bool of shape {target.shape}, got {mask.dtype} {mask.shape}")
        keep &= mask
    p = pred[keep].astype(np.int64)                  # (n,) evaluated voxels
    g = target[keep].astype(np.int64)
    if g.size and (g.min() < 0 or g.max() >= NUM_CLASSES):
        raise ValueError(f"target holds ids outside 0..{NUM_CLASSES - 1} and {IGNORE}: "
                         f"{sorted(set(np.unique(g[(g < 0) | (g >= NUM_CLASSES)]).tolist()))[:5]}")
    bad = (p < 0) | (p >= NUM_CLASSES)
    if bad.any():
        raise ValueError(f"{name} holds {int(bad.sum())} evaluated voxels with ids outside "
                         f"0..{NUM_CLASSES - 1} (e.g. {int(p[bad][0])})")
    counts = np.bincount(p * NUM_CLASSES + g, minlength=NUM_CLASSES * NUM_CLASSES)
    return counts.reshape(NUM_CLASSES, NUM_CLASSES)  # (pred, gt)


def confusion_matrix_reference(pred, target, mask=None) -> np.ndarray:
    """Slow, obviously correct version of ``confusion_matrix``: one voxel at a time."""
    pred, target = np.asarray(pred), np.asarray(target)
    conf = np.zeros((NUM_CLASSES, NUM_CLASSES), dtype=np.int64)
    for idx in np.ndindex(target.shape):
        if target[idx] == IGNORE or (mask is not None and not mask[idx]):
            continue
        conf[int(pred[idx]), int(target[idx])] += 1
    return conf


def _ratio(num, den, absent: str) -> float:
    if den == 0:
        return float("nan") if absent == "nan" else 0.0
    return 100.0 * float(num) / float(den)


def _mean(values) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[~np.isnan(v)]
    return float(v.mean()) if v.size else float("nan")


def metrics_from_confusion(conf, absent: str = "nan") -> dict:
    """Scores (percent) from a (20, 20) ``conf[pred, gt]`` matrix.

    Returns ``{"iou", "precision", "recall", "miou", "miou_obj", "miou_bg",
    "per_class": {name: IoU}, "n_voxels", "confusion"}``. ``absent``: "nan" (default, a
    0/0 score is NaN and left out of the means) or "zero" (the API: 0 and averaged in).
    """
    if absent not in ("nan", "zero"):
        raise ValueError(f"absent must be 'nan' or 'zero', got {absent!r}")
    conf = np.asarray(conf, dtype=np.int64)
    if conf.shape != (NUM_CLASSES, NUM_CLASSES):
        raise ValueError(f"confusion matrix must be ({NUM_CLASSES}, {NUM_CLASSES}), got {conf.shape}")
    tp = np.diag(conf)
    fp = conf.sum(axis=1) - tp                       # predicted c, ground truth other
    fn = conf.sum(axis=0) - tp                       # ground truth c, predicted other
    per_class = {CLASS_NAMES[c]: _ratio(tp[c], tp[c] + fp[c] + fn[c], absent) for c in range(1, NUM_CLASSES)}
    ious = [per_class[CLASS_NAMES[c]] for c in range(1, NUM_CLASSES)]
    occ_tp = conf[1:, 1:].sum()                      # predicted occupied & occupied
    return {
        "iou": _ratio(occ_tp, conf.sum() - conf[0, 0], absent),
        "precision": _ratio(occ_tp, conf[1:, :].sum(), absent),
        "recall": _ratio(occ_tp, conf[:, 1:].sum(), absent),
        "miou": _mean(ious),
        "miou_obj": _mean([per_class[CLASS_NAMES[c]] for c in FOREGROUND]),
        "miou_bg": _mean([per_class[CLASS_NAMES[c]] for c in BACKGROUND]),
        "per_class": per_class,
        "n_voxels": int(conf.sum()),
        "confusion": conf.tolist(),
    }


class SSCMetrics:
    """Accumulates one confusion matrix over a split (and one over the FoV) and scores it.

        m = SSCMetrics()
        for batch, out in ...:
            m.add(out["ssc_logits"].argmax(1), batch["target"], mask=batch["fov_mask_out"])
        res = m.compute()      # {"all": {...}, "fov": {...} or None, "n_frames": int}

    ``add(pred, target, mask=None)``: pred/target learning ids of equal shape ((X, Y, Z) or
    a (B, X, Y, Z) batch, numpy or torch), target 255 = ignored; ``mask`` the FoV (bool,
    same shape): voxels outside it count in "all" and not in "fov". Either every call
    passes a mask or none does.
    """

    def __init__(self, absent: str = "nan"):
        self.absent = absent
        self.reset()

    def reset(self) -> None:
        self.conf = np.zeros((NUM_CLASSES, NUM_CLASSES), dtype=np.int64)
        self.conf_fov = np.zeros((NUM_CLASSES, NUM_CLASSES), dtype=np.int64)
        self.n_frames = 0
        self._with_mask: bool | None = None

    def add(self, pred, target, mask=None) -> None:
        has = mask is not None
        if self._with_mask is not None and has != self._with_mask:
            raise ValueError("SSCMetrics.add: pass the FoV mask on every call or on none")
        self._with_mask = has
        self.conf += confusion_matrix(pred, target)
        if has:
            self.conf_fov += confusion_matrix(pred, target, mask)
        shape = np.shape(target)
        self.n_frames += int(np.prod(shape[:-3])) if len(shape) > 3 else 1

    def merge(self, other: "SSCMetrics") -> None:
        """Add another accumulator's counts (e.g. from another DDP rank)."""
        self.conf += other.conf
        self.conf_fov += other.conf_fov
        self.n_frames += other.n_frames

    def compute(self) -> dict:
        return {
            "all": metrics_from_confusion(self.conf, self.absent),
            "fov": metrics_from_confusion(self.conf_fov, self.absent) if self._with_mask else None,
            "n_frames": self.n_frames,
            "absent": self.absent,
        }


# --------------------------------------------------------------------------- label volumes
def upsample_labels(pred, factor: int) -> np.ndarray:
    """Nearest-neighbour upsampling of a label volume (X, Y, Z) -> (X*f, Y*f, Z*f).

    Used to write lite predictions (128 x 128 x 16) on the benchmark's 256 x 256 x 32 grid:
    every fine voxel takes its coarse voxel's label (coarse voxel i covers fine voxels
    i*f .. i*f + f - 1 on each axis, as ``geometry.downsample_labels`` groups them).
    """
    pred = as_numpy(pred, "pred")
    if pred.ndim != 3:
        raise ValueError(f"pred must be (X, Y, Z), got {pred.shape}")
    if int(factor) != factor or factor < 1:
        raise ValueError(f"factor must be a positive integer, got {factor}")
    f = int(factor)
    out = np.repeat(np.repeat(np.repeat(pred, f, axis=0), f, axis=1), f, axis=2)
    return out                                        # (X*f, Y*f, Z*f)


# --------------------------------------------------------------------------- JSON
def to_jsonable(obj):
    """NaN -> None (JSON null), numpy scalars -> Python, recursively."""
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return None if math.isnan(float(obj)) else float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def summary(metrics: dict) -> dict:
    """The top-level keys of ``evaluate --json``: iou .. miou_bg and per_class (percent)."""
    return {**{k: metrics[k] for k in METRIC_KEYS}, "per_class": dict(metrics["per_class"])}


__all__ = [
    "SSCMetrics", "confusion_matrix", "confusion_matrix_reference", "metrics_from_confusion",
    "upsample_labels", "to_jsonable", "summary", "METRIC_KEYS",
]
