"""Running a trained model: predictions, in-memory evaluation, the benchmark's prediction tree.

The model predicts on the preset's output grid (lite 128x128x16). For the official tree the
labels are upsampled to 256x256x32 by nearest neighbour (each lite voxel becomes a 2x2x2
block), mapped to raw ids with learning_map_inv and written as uint16, one file a frame.

Two grids, never mixed in one figure:
  * ``evaluate_model``: the preset's grid (lite 128 x 128 x 16 of 0.4 m), against labels
    downsampled by MonoScene's majority rule: what the model was trained on;
  * ``official_scores``: the 256 x 256 x 32 grid of 0.2 m, the way a user scores a
    submission: ``write_prediction_tree`` then ``prediction_tree.evaluate_tree`` against the
    full-resolution labels on disk. Only these stand beside the paper's numbers.
    ``evaluate_both`` gives the two from one forward a frame (what the demo and the
    ablation call).
The link-by-link diagnostics: ``evaluate_detection`` (the detector as a stage-2 forward
leaves it), ``depth_absrel`` (the depth the lifting reads), ``fusion_mode`` (fusion on,
bypassed, or fed ground-truth boxes).
"""
from __future__ import annotations

import contextlib
import shutil
from pathlib import Path

import numpy as np
import torch

from .config import Config


@torch.no_grad()
def predict_batch(model, batch: dict, bf16: bool | None = False) -> dict:
    """Forward in eval mode; returns the model output plus ``pred`` (B, X, Y, Z) int64.
    ``bf16``: autocast as ``runtime.autocast`` (None = bf16 on CUDA only; the default False is float32)."""
    from .runtime import autocast

    model.eval()
    with autocast(batch["img"].device, bf16):
        out = model(batch, stage=3)
    out["pred"] = class_argmax(out["ssc_logits"])
    return out


def class_argmax(logits: torch.Tensor) -> torch.Tensor:
    """``logits.argmax(dim=1)``: (B, K, ...) -> (B, ...) int64, the first largest of the K
    class scores of every voxel; the same indices, ties and NaN included.

    On CPU it is one pass per class with a running maximum (``x_k > best`` keeps the first
    of equal scores, as argmax does), because PyTorch's CPU argmax over a non-innermost axis
    took 58-92 ms on the lite logits (1, 20, 128, 128, 16) against 24 ms for the passes (AMD
    EPYC, one thread; a lite forward is about 130 ms). With a NaN (which argmax takes as the
    largest) or on another device it is ``argmax`` itself."""
    if logits.dim() < 2 or logits.device.type != "cpu" or logits.shape[1] < 2 or torch.isnan(logits).any():
        return logits.argmax(dim=1)
    best = logits[:, 0].clone()                                                  # (B, ...)
    idx = torch.zeros(best.shape, dtype=torch.long)
    for k in range(1, logits.shape[1]):
        xk = logits[:, k]                                                        # (B, ...) view
        idx.masked_fill_(xk > best, k)
        torch.maximum(best, xk, out=best)
    return idx


@contextlib.contextmanager
def fusion_mode(model, mode: str):
    """Run the block with ``model.fusion_mode = mode`` ("pred", "off", "gt"); restored after."""
    from .model.ocsop import FUSION_MODES
    from .runtime import unwrap

    core = unwrap(model)
    if mode not in FUSION_MODES:
        raise ValueError(f"fusion mode must be one of {FUSION_MODES}, got {mode!r}")
    if mode != "pred" and getattr(core, "fusion", None) is None:
        raise ValueError(f"fusion mode {mode!r} needs a model with a fusion (settings I, II), got setting {core.setting}")
    old = core.fusion_mode
    core.fusion_mode = mode
    try:
        yield model
    finally:
        core.fusion_mode = old


def iterate(dataset, collate, batch_size: int = 1):
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate)
    yield from loader


@torch.no_grad()
def evaluate_model(model, dataset, collate, cfg: Config, *, device="cpu", progress: bool = False,
                   with_detection: bool = True, tree_root=None) -> dict:
    """SSC metrics on the preset grid (whole volume and camera FoV) and detection AP.

    Returns ``{"all": metrics, "fov": metrics, "n_frames": n, "detection": AP dict or None}``
    with the fields of ``evaluation.SSCMetrics.compute`` (percent). ``tree_root``: also
    write every frame's prediction there, as ``write_prediction_tree`` does, from the same
    forward (``evaluate_both``).
    """
    from tqdm.auto import tqdm

    from .evaluation import SSCMetrics
    from .runtime import move_batch

    metrics = SSCMetrics()
    det_eval = None
    if with_detection and getattr(model, "detector", None) is not None:
        from .detection_eval import DetectionEvaluator

        det_eval = DetectionEvaluator(classes=cfg.det.classes)
    n = 0
    for batch in tqdm(iterate(dataset, collate), total=len(dataset), desc="evaluate", disable=not progress):
        batch = move_batch(batch, torch.device(device))
        out = predict_batch(model, batch, bf16=cfg.train.bf16)
        pred = out["pred"].cpu().numpy()
        if tree_root is not None:
            write_batch_predictions(pred, batch, cfg, tree_root)
        target = batch["target"].cpu().numpy()
        fov = batch["fov_mask_out"].cpu().numpy()
        for b in range(pred.shape[0]):
            metrics.add(pred[b], target[b], mask=fov[b])
            n += 1
            if det_eval is not None and "boxes" in out and "boxes" in batch:
                det_eval.add(out["boxes"][b], out["scores"][b], out["labels"][b], batch["boxes"][b],
                             batch["box_labels"][b], peak_xy=out["det"]["peak_xy"][b])
    result = metrics.compute()                     # {"all": ..., "fov": ..., "n_frames": ...}
    result["detection"] = None
    if det_eval is not None:
        result["detection"] = det_eval.compute()
    return result


@torch.no_grad()
def write_prediction_tree(model, dataset, collate, cfg: Config, out_root, *, device="cpu",
                          progress: bool = True) -> int:
    """Predict every frame of ``dataset`` and write ``out_root/sequences/SS/predictions/NNNNNN.label``."""
    from tqdm.auto import tqdm

    from .runtime import move_batch

    n = 0
    for batch in tqdm(iterate(dataset, collate), total=len(dataset), desc="predict", disable=not progress):
        batch = move_batch(batch, torch.device(device))
        n += write_batch_predictions(predict_batch(model, batch, bf16=cfg.train.bf16)["pred"].cpu().numpy(),
                                     batch, cfg, out_root)
    return n


def write_batch_predictions(pred: np.ndarray, batch: dict, cfg: Config, out_root) -> int:
    """pred (B, X, Y, Z) learning ids on the preset grid -> one
    ``out_root/sequences/SS/predictions/NNNNNN.label`` per frame of ``batch["meta"]``,
    upsampled to 256 x 256 x 32 by nearest neighbour. Returns the number written."""
    from .evaluation import upsample_labels
    from .prediction_tree import write_prediction

    pred = pred.astype(np.uint8)
    for b, meta in enumerate(batch["meta"]):
        write_prediction(Path(out_root), meta["sequence"], meta["frame"], upsample_labels(pred[b], cfg.grid.scale))
    return len(batch["meta"])


@torch.no_grad()
def evaluate_detection(model, dataset, collate, cfg: Config, *, device="cpu") -> dict | None:
    """Detection AP and candidate recall of the model as it is now, from a stage-2 forward
    (backbone + head, no U-Net) in eval mode, boxes selected as at stage 3 (objectness
    threshold, NMS, max_boxes). None for a model without detector or data without boxes."""
    from .detection_eval import DetectionEvaluator
    from .runtime import autocast, move_batch

    if getattr(model, "detector", None) is None:
        return None
    ev = DetectionEvaluator(classes=cfg.det.classes)
    model.eval()
    seen = False
    for batch in iterate(dataset, collate):
        if "boxes" not in batch:
            continue
        seen = True
        batch = move_batch(batch, torch.device(device))
        with autocast(batch["img"].device, cfg.train.bf16):
            det = model(batch, stage=2)["det"]
        boxes, scores, labels, _ = model.select_boxes(det)
        for b in range(len(boxes)):
            ev.add(boxes[b], scores[b], labels[b], batch["boxes"][b], batch["box_labels"][b], peak_xy=det["peak_xy"][b])
    return ev.compute() if seen else None


@torch.no_grad()
def depth_estimate(model, batch, cfg: Config) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, str]:
    """(estimate, reference, ok, source) of one batch, the pixels ``depth_absrel`` scores.

    estimate, reference (B, h, w); ok (B, h, w) bool: the reference lies in [depth_min,
    depth_max) and the estimate is positive.  Settings I-III: the EDD's expected depth
    sum_k p_k centre_k at its finest lifting scale against the depth min-pooled to that size
    (as the depth loss sees it); setting IV: its external depth (``ext_depth``, else
    ``lifting.noisy_depth`` of the rendered depth) against the rendered depth.  ``batch`` is on
    the model's device and holds ``depth``; the model is used as it is (call ``eval()``)."""
    from .losses import pool_depth_min
    from .model.lifting import depth_bin_centres, noisy_depth
    from .model.ocsop import frame_seed
    from .runtime import autocast

    e = cfg.edd
    if model.edd is not None:
        with autocast(batch["img"].device, cfg.train.bf16):
            logits = model.edd(batch["img"])[0][0].float()                          # (B, D, h, w) finest scale
        centres = depth_bin_centres(d_min=e.depth_min, d_max=e.depth_max, num_bins=logits.shape[1],
                                    spacing=e.depth_spacing).to(logits)              # (D,)
        est = (logits.softmax(1) * centres[None, :, None, None]).sum(1)              # (B, h, w)
        ref = pool_depth_min(batch["depth"], tuple(est.shape[1:]))                   # (B, h, w)
        source = "EDD expected depth"
    else:
        ref = batch["depth"]                                                          # (B, H, W)
        if "ext_depth" in batch:
            est, source = batch["ext_depth"], "ext_depth"
        else:
            metas = batch.get("meta") or [None] * ref.shape[0]
            seeds = [frame_seed(m, b) for b, m in enumerate(metas)]                    # as OCSOP.lift
            est, source = noisy_depth(ref, seeds=seeds, **model.pl_noise), "noisy_depth (synthetic external)"
    ok = (ref >= e.depth_min) & (ref < e.depth_max) & (est > 0)
    return est, ref, ok, source


@torch.no_grad()
def depth_absrel(model, dataset, collate, cfg: Config, *, device="cpu") -> dict:
    """AbsRel = mean |d_hat - d| / d of the depth the model lifts, over the pixels whose
    rendered / measured depth d lies in [depth_min, depth_max), pooled over the frames
    (``depth_estimate`` says which estimate and which reference, per setting).
    Returns {"absrel", "n_pixels", "source", "size"}; absrel NaN without any depth."""
    from .runtime import move_batch

    model.eval()
    num, n, size, source = 0.0, 0, None, None
    for batch in iterate(dataset, collate):
        batch = move_batch(batch, torch.device(device))
        if not bool(torch.as_tensor(batch.get("has_depth", False)).any()):
            continue
        est, ref, ok, source = depth_estimate(model, batch, cfg)
        num += float(((est - ref).abs() / ref.clamp(min=1e-6))[ok].sum())
        n += int(ok.sum())
        size = tuple(est.shape[1:])
    return {"absrel": num / n if n else float("nan"), "n_pixels": n, "source": source, "size": size}


def official_scores(model, dataset, collate, cfg: Config, work_dir, *, device="cpu", keep: bool = False,
                    progress: bool = False) -> dict:
    """Score ``dataset`` (on-disk SemanticKITTI frames with full-resolution labels) at the
    official 256 x 256 x 32 grid, exactly as a user scores a submission: the prediction tree
    (``write_prediction_tree``, under ``work_dir/pred``) read back by
    ``prediction_tree.evaluate_tree`` against the labels on disk. The tree (4 MiB a frame) is
    deleted afterwards unless ``keep``. Returns evaluate_tree's dict (+ "grid")."""
    def write(pred_root):
        write_prediction_tree(model, dataset, collate, cfg, pred_root, device=device, progress=progress)

    return _scored_tree(dataset, work_dir, write, keep, "official_scores")[1]


def evaluate_both(model, dataset, collate, cfg: Config, work_dir, *, device="cpu", keep: bool = False,
                  with_detection: bool = True) -> tuple[dict, dict]:
    """(``evaluate_model``, ``official_scores``) of ``dataset`` from one forward per frame:
    each prediction is scored on the preset grid and written to the tree that
    ``prediction_tree.evaluate_tree`` then scores at 256 x 256 x 32. The figures are those of
    the two calls (the eval-mode forward is deterministic; tests/test_experiments.py checks
    them equal); it saves the second pass over the frames, about 5 s of 16 lite frames here."""
    def write(pred_root):
        return evaluate_model(model, dataset, collate, cfg, device=device, with_detection=with_detection,
                              tree_root=pred_root)

    return _scored_tree(dataset, work_dir, write, keep, "evaluate_both")


def _scored_tree(dataset, work_dir, write, keep: bool, who: str) -> tuple:
    """``write(work_dir / "pred")`` into an emptied tree, then ``evaluate_tree`` against the
    dataset's own labels; the tree is deleted afterwards unless ``keep``. Returns (what
    write returned, evaluate_tree's dict + "grid")."""
    from .prediction_tree import evaluate_tree

    root = getattr(dataset, "root", None)
    if root is None or not hasattr(dataset, "frames"):
        raise ValueError(f"{who} needs an on-disk SemanticKITTIDataset (its root holds the labels)")
    pred_root = Path(work_dir) / "pred"
    if pred_root.exists():
        shutil.rmtree(pred_root)
    try:
        written = write(pred_root)
        res = evaluate_tree(pred_root, root, sequences=sorted({s for s, _ in dataset.frames}))
    finally:
        if not keep and pred_root.exists():
            shutil.rmtree(pred_root)
    res["grid"] = "256x256x32 (0.2 m), predict -> evaluate"
    return written, res
