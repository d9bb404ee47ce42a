"""What a model trained only on the synthetic world says about a real KITTI photo.

    python -c "from ocsop_lite.realcheck import main; main()" CHECKPOINT KITTI_ROOT SEQ FRAME

Real SemanticKITTI voxel labels are 4 MiB a frame and are not in the samples, so the check
scores the prediction where real labels exist: at the frame's own labelled LiDAR points
(``velodyne/NNNNNN.bin`` + ``labels/NNNNNN.label``, lower 16 bits = raw SemanticKITTI id).
Every labelled point inside the volume and the camera's view falls in one 0.2 m voxel of the
256 x 256 x 32 grid (the lite prediction upsampled, as ``predict`` writes it); per class of the
points we report the share whose voxel is predicted as that class, the share predicted empty,
and the class the model predicts most often there. A scan's points are surfaces, so this
measures "is the visible surface given the right class", not completion.
We chose this because it is the only real ground truth the samples hold; the numbers are one
frame's and say nothing about SemanticKITTI's validation set.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from . import classes, geometry
from .config import CROP_H, CROP_W, FULL_DIMS, FULL_VOXEL_SIZE, VOXEL_ORIGIN


def point_check(pred_256: np.ndarray, points: np.ndarray, point_labels: np.ndarray, K, T) -> dict:
    """Per class of the labelled points in the volume and the FoV: n, recall of that class at its
    voxel, share predicted empty, the most predicted class. pred_256 (256, 256, 32) learning ids;
    points (N, 3) LiDAR metres; point_labels (N,) learning ids (255 = ignored)."""
    idx = np.floor((points - np.asarray(VOXEL_ORIGIN)) / FULL_VOXEL_SIZE).astype(np.int64)   # (N, 3)
    inside = np.all((idx >= 0) & (idx < np.asarray(FULL_DIMS)), axis=1)
    uv, z = geometry.project_points(points, T, K)                                            # (N, 2), (N,)
    fov = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < CROP_W) & (uv[:, 1] >= 0) & (uv[:, 1] < CROP_H)
    keep = inside & fov & (point_labels != classes.IGNORE) & (point_labels != 0)
    pred = pred_256[idx[keep, 0], idx[keep, 1], idx[keep, 2]]
    lab = point_labels[keep]
    out = {"n_points": int(keep.sum()), "per_class": {}}
    for c in np.unique(lab):
        m = lab == c
        vals, counts = np.unique(pred[m], return_counts=True)
        out["per_class"][classes.CLASS_NAMES[int(c)]] = {
            "n": int(m.sum()), "recall": float((pred[m] == c).mean()), "empty": float((pred[m] == 0).mean()),
            "most_predicted": classes.CLASS_NAMES[int(vals[np.argmax(counts)])]}
    out["overall_recall"] = float((pred == lab).mean()) if len(lab) else float("nan")
    out["overall_empty"] = float((pred == 0).mean()) if len(lab) else float("nan")
    return out


def check_frame(checkpoint, root, sequence: str, frame: str) -> dict:
    """Predict one real frame with ``checkpoint`` and score it at its labelled LiDAR points."""
    import torch

    from .checkpoint import model_from_checkpoint
    from .data import semantic_kitti as sk
    from .data.dataset import SemanticKITTIDataset, collate
    from .evaluation import upsample_labels
    from .inference import predict_batch

    model, cfg, ck = model_from_checkpoint(checkpoint)
    root = Path(root)
    ds = SemanticKITTIDataset(root, cfg, split=[sequence], require_label=False, frames=[(sequence, frame)])
    batch = collate([ds[0]])
    with torch.no_grad():
        pred = predict_batch(model, batch)["pred"][0].numpy().astype(np.uint8)           # (X, Y, Z) preset grid
    pred_256 = upsample_labels(pred, cfg.grid.scale)                                      # (256, 256, 32)
    s = root / "sequences" / sequence
    calib = sk.read_calib(s / "calib.txt")
    K, T = sk.cam_params(calib)
    res = {"checkpoint": Path(checkpoint).name, "setting": ck["setting"], "frame": f"{sequence}/{frame}",
           "predicted_occupied_share": float((pred != 0).mean())}
    occ = pred[pred != 0]
    vals, counts = np.unique(occ, return_counts=True)
    res["predicted_classes"] = {classes.CLASS_NAMES[int(v)]: round(float(c) / max(1, len(occ)), 4)
                                for v, c in sorted(zip(vals, counts), key=lambda t: -t[1])[:8]}
    velo, labels = s / "velodyne" / f"{frame}.bin", s / "labels" / f"{frame}.label"
    if velo.is_file() and labels.is_file():
        pts = sk.read_velodyne(velo)[:, :3]
        raw = sk.read_point_labels(labels, n_points=len(pts))          # one uint32 per point, or a clear error
        res["points"] = point_check(pred_256, pts, classes.to_learning(raw), K, T)
    return res


def main(argv=None) -> int:
    a = sys.argv[1:] if argv is None else argv
    if len(a) != 4:
        print("usage: CHECKPOINT KITTI_ROOT SEQ FRAME", file=sys.stderr)
        return 2
    print(json.dumps(check_frame(*a), indent=1))
    return 0
