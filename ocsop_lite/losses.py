"""SSC losses of the main branch: weighted cross-entropy, MonoScene's scene-class affinity
losses, and the depth-bin loss of the EDD's depth decoder.

    terms = ssc_losses(out, batch, cfg)          # {"ce", "sem_scal", "geo_scal", "depth"}
    loss = sum(terms.values())                   # each term is already weighted by cfg.loss

The paper says (Sec. III-A, IV): the main branch is MonoScene's paradigm; it gives no
loss for it. We chose MonoScene's losses (monoscene/loss/ssc_loss.py), exactly:

* ``ce``: cross-entropy weighted by 1 / ln(f + 0.001) (``classes.CLASS_WEIGHTS``),
  ignoring 255, mean over the voxels as ``nn.CrossEntropyLoss(weight=...)`` does
  (sum_n w_{y_n} l_n / sum_n w_{y_n}).
* ``sem_scal`` (scene-class affinity, semantic): for every class c present in the target,
  with p = softmax probability of c and t = [y == c] over the non-255 voxels,
  precision P = sum p t / sum p, recall R = sum p t / sum t,
  specificity S = sum (1 - p)(1 - t) / sum (1 - t); loss_c = BCE(P, 1) + BCE(R, 1) + BCE(S, 1),
  averaged over the present classes (a term is skipped when its denominator is 0).
* ``geo_scal`` (geometric): the same three terms for "occupied" (p = 1 - p_empty,
  t = [y != 0]), specificity on the empty probability.
  BCE(x, 1) = -max(log x, -100), as torch's ``binary_cross_entropy``.
* ``depth``: CaDDN's depth supervision: cross-entropy of the depth logits against the bin
  of the measured depth, at every lifting scale, over the pixels that have a depth in
  [d_min, d_max) (mean over those pixels, then over scales). The input-resolution depth
  map (``batch["depth"]``, 0 = no value) is min-pooled to each scale's size (the nearest
  surface in the block is the one the block sees; averaging would invent depths between
  a car and the wall behind it). Why cross-entropy on bins and not a regression on the
  expected depth: the lifting uses the *distribution*, and only a per-bin loss makes it
  peak at the right bin; an L1 on E[d] is satisfied by a bimodal distribution that
  smears the feature over two wrong depths.

A batch without depth (``has_depth`` all False) while the depth term is on raises
ValueError; turn the term off with ``cfg.loss.depth = 0`` or ``use_depth=False``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .classes import CLASS_WEIGHTS, IGNORE
from .model.lifting import depth_to_bin_index


def _bce_one(x: torch.Tensor) -> torch.Tensor:
    """BCE(x, target 1) = -max(log x, -100), element-wise, via torch's binary_cross_entropy
    (as MonoScene; its backward is finite at x = 0). x is clamped to [0, 1] against rounding."""
    x = x.clamp(0.0, 1.0)
    return F.binary_cross_entropy(x, torch.ones_like(x), reduction="none")


def weighted_ce(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """logits (B, K, X, Y, Z), target (B, X, Y, Z) int64 with 255 ignored -> scalar."""
    if weight is None:
        weight = torch.as_tensor(CLASS_WEIGHTS, dtype=logits.dtype, device=logits.device)
    return F.cross_entropy(logits, target, weight=weight.to(logits), ignore_index=IGNORE)


def sem_scal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MonoScene's semantic scene-class affinity loss (vectorised over the present classes)."""
    K = logits.shape[1]
    prob = logits.softmax(dim=1).movedim(1, -1)                      # (B, X, Y, Z, K)
    mask = target != IGNORE
    present = torch.bincount(target[mask], minlength=K) > 0          # (K,) classes in the target
    if not present.any():
        return logits.sum() * 0.0
    p = prob[mask][:, present]                                       # (M, K') probabilities of present classes
    t = F.one_hot(target[mask], K)[:, present].to(p)                 # (M, K')
    inter = (p * t).sum(0)                                           # (K',)
    p_sum, t_sum, neg_sum = p.sum(0), t.sum(0), (1 - t).sum(0)
    safe = lambda s: torch.where(s > 0, s, torch.ones_like(s))       # noqa: E731  (term skipped when s == 0)
    precision = inter / safe(p_sum)
    recall = inter / safe(t_sum)
    spec = ((1 - p) * (1 - t)).sum(0) / safe(neg_sum)
    per_class = ((p_sum > 0) * _bce_one(precision) + (t_sum > 0) * _bce_one(recall)
                 + (neg_sum > 0) * _bce_one(spec))                  # (K',)
    return per_class.mean()


def geo_scal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MonoScene's geometric scene-class affinity loss (occupied vs empty)."""
    prob = logits.softmax(dim=1)
    mask = target != IGNORE
    empty = prob[:, 0][mask]                                         # (M,)
    occ = 1 - empty
    t = (target[mask] != 0).to(occ)                                  # (M,)
    inter = (occ * t).sum()
    precision = inter / occ.sum()
    recall = inter / t.sum()
    spec = ((1 - t) * empty).sum() / (1 - t).sum()
    return _bce_one(precision) + _bce_one(recall) + _bce_one(spec)


def pool_depth_min(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Min-pool a depth map (B, H, W) (0 = no value) to (B, h, w); 0 where a block has no value."""
    big = torch.where(depth > 0, depth, torch.full_like(depth, float("inf")))
    pooled = -F.adaptive_max_pool2d(-big[:, None], size)[:, 0]      # (B, h, w)
    return torch.where(torch.isfinite(pooled), pooled, torch.zeros_like(pooled))


def depth_loss(depth_logits, depth: torch.Tensor, *, d_min: float, d_max: float, spacing: str = "lid") -> torch.Tensor:
    """CE on depth bins at every scale. depth_logits: list of (B, D, h_s, w_s); depth (B, H, W)."""
    terms = []
    for lg in depth_logits:
        B, D, h, w = lg.shape
        if depth.shape[0] != B:
            raise ValueError(f"batch['depth']: expected batch size {B}, got {tuple(depth.shape)}")
        target = depth_to_bin_index(pool_depth_min(depth, (h, w)), d_min=d_min, d_max=d_max,
                                    num_bins=D, spacing=spacing, invalid=-1)        # (B, h, w)
        if (target >= 0).any():
            terms.append(F.cross_entropy(lg, target, ignore_index=-1))
        else:
            terms.append(lg.sum() * 0.0)
    return torch.stack(terms).mean()


def ssc_losses(out: dict, batch: dict, cfg, *, use_depth: bool | None = None, class_weights=None) -> dict:
    """Weighted loss terms of the main branch; keys with weight 0 are left out.

    out: the model's dict (``ssc_logits`` (B, 20, X, Y, Z), ``depth_logits`` when it has an
    EDD); batch: ``target`` (B, X, Y, Z) int64 (255 ignored), ``depth`` (B, H, W), ``has_depth`` (B,).
    ``use_depth=False`` turns the depth term off (None: on when cfg.loss.depth > 0 and the
    model has depth logits).
    """
    w = cfg.loss
    logits, target = out["ssc_logits"], batch["target"]
    if target.dim() != 4 or logits.dim() != 5 or logits.shape[:1] + logits.shape[2:] != target.shape:
        raise ValueError(f"batch['target']: expected (B, X, Y, Z) = {(logits.shape[0], *logits.shape[2:])} "
                         f"to match ssc_logits {tuple(logits.shape)}, got {tuple(target.shape)}")
    if torch.is_floating_point(target):
        raise ValueError(f"batch['target']: expected int64 learning ids, got {target.dtype}")
    bad = (target != IGNORE) & ((target < 0) | (target >= logits.shape[1]))
    if bad.any():
        raise ValueError(f"batch['target']: ids must be in 0..{logits.shape[1] - 1} or 255, got {target[bad][0].item()}")
    terms = {}
    if w.ce:
        terms["ce"] = w.ce * weighted_ce(logits, target, class_weights)
    if w.sem_scal:
        terms["sem_scal"] = w.sem_scal * sem_scal_loss(logits, target)
    if w.geo_scal:
        terms["geo_scal"] = w.geo_scal * geo_scal_loss(logits, target)
    if use_depth is None:
        use_depth = bool(w.depth) and "depth_logits" in out
    if use_depth:
        if "depth_logits" not in out:
            raise ValueError("the depth loss is on but the model output has no 'depth_logits' (setting IV has no EDD)")
        if "depth" not in batch or not torch.as_tensor(batch.get("has_depth", False)).any():
            raise ValueError("batch['depth']: the depth loss is on (cfg.loss.depth > 0) but the batch has no depth "
                             "(has_depth all False); set loss.depth=0 or call ssc_losses(..., use_depth=False)")
        depth = batch["depth"]
        if depth.dim() != 3 or depth.shape[0] != logits.shape[0]:
            raise ValueError(f"batch['depth']: expected (B, H, W) with B = {logits.shape[0]}, got {tuple(depth.shape)}")
        e = cfg.edd
        terms["depth"] = w.depth * depth_loss(out["depth_logits"], depth, d_min=e.depth_min, d_max=e.depth_max,
                                              spacing=e.depth_spacing)
    return terms
