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
* ``depth``: CaDDN-style depth supervision without its focal term and foreground weighting (we
  chose plain cross-entropy): cross-entropy of the depth logits against the bin
  of the measured depth, at every lifting scale, over the pixels that have a depth in
  [d_min, d_max) (mean over those pixels, then over scales). The input-resolution depth
  map (``batch["depth"]``, 0 = no value) is min-pooled to each scale's size (the nearest
  surface in the block is the one the block sees; averaging would invent depths between
  a car and the wall behind it). Why cross-entropy on bins and not a regression on the
  expected depth: the lifting uses the *distribution*, and only a per-bin loss makes it
  peak at the right bin; an L1 on E[d] is satisfied by a bimodal distribution that
  smears the feature over two wrong depths.

How they are computed (we chose, for speed at the 128 x 128 x 16 lite grid; the values
are MonoScene's): all three terms depend on the softmax probabilities p only through a
few sums over the voxels: the weighted CE through sum_n w_n (-log p_{n, y_n}), sem_scal
and geo_scal through, per class c, P_c = sum_n p_nc and I_c = sum_{n: y_n = c} p_nc (over
the non-255 voxels; the target counts T_c and the voxel count M are constants): precision
I_c / P_c, recall I_c / T_c, specificity sum (1 - p)(1 - t) / sum (1 - t) =
(M - P_c - T_c + I_c) / (M - T_c); geo_scal's are those of class 0 (empty) read the
other way round. ``softmax_stats`` computes these sums in one pass over the logits and
has a hand-written backward (``_SoftmaxStats``), one more pass, instead of autograd's
chain of softmax, masks, gathers and sums over (N, K) tensors. The logits may be in any
memory layout; the sub-voxel head's channels-last logits are read contiguously.
tests/test_losses.py checks the values against hand-computed ones and MonoScene's code,
and the gradients against autograd through the plain formulas.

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


class _SoftmaxStats(torch.autograd.Function):
    """Sums of softmax probabilities over voxels, with a fused backward.

    forward(z (B, K, N) logits (any strides), y (B, N) int64 class (any value where m = 0),
    m (B, N) 1 / 0 valid, w (B, N) CE weight of each voxel (0 where invalid)) -> (ce_num, P, I):
      ce_num = sum_n w_n (-log p_{n, y_n}),  P_c = sum_n m_n p_nc,  I_c = sum_n m_n [y_n = c] p_nc
    (n runs over the batch and the voxels). backward, with p = softmax(z) (saved) and the
    output gradients (g, gP, gI):
      dL/dz_nk = p_nk (a_n + m_n gP_k) + [k = y_n] b_n,
      a_n = g w_n - m_n (sum_c p_nc gP_c) - m_n gI_{y_n} p_{n, y_n},  b_n = -g w_n + m_n gI_{y_n} p_{n, y_n},
    the softmax Jacobian p_nk ([c = k] - p_nc) contracted with each sum's gradient.
    Half / bfloat16 logits are computed in float32."""

    @staticmethod
    def forward(ctx, z, y, m, w):
        dtype = z.dtype
        zf = z.float() if dtype in (torch.float16, torch.bfloat16) else z
        p = torch.softmax(zf, dim=1)                                       # (B, K, N)
        py = p.gather(1, y[:, None])[:, 0]                                 # (B, N) p of the target class
        lpy = torch.log(py.clamp(min=torch.finfo(p.dtype).tiny))          # log p_y (floored where p_y underflows)
        ce_num = -(w * lpy).sum()
        P = torch.einsum("bkn,bn->k", p, m)                               # (K,)
        I = torch.zeros(p.shape[1], dtype=p.dtype, device=p.device).index_add_(0, y.reshape(-1), (m * py).reshape(-1))
        ctx.save_for_backward(p, py, y, m, w)
        ctx.in_dtype = dtype
        return ce_num, P, I

    @staticmethod
    def backward(ctx, g_ce, gP, gI):
        p, py, y, m, w = ctx.saved_tensors
        K = p.shape[1]
        zero = torch.zeros(K, dtype=p.dtype, device=p.device)
        g_ce = zero[0] if g_ce is None else g_ce.to(p.dtype)
        gP = zero if gP is None else gP.to(p.dtype)
        gI = zero if gI is None else gI.to(p.dtype)
        s = torch.einsum("bkn,k->bn", p, gP)                              # (B, N) sum_c p_nc gP_c
        gIy = gI[y] * py * m                                               # (B, N)
        a = g_ce * w - m * s - gIy
        b = -g_ce * w + gIy
        grad = p * gP[None, :, None]                                       # (B, K, N), p's strides
        grad.mul_(m[:, None]).addcmul_(p, a[:, None])
        grad.scatter_add_(1, y[:, None], b[:, None])
        return grad.to(ctx.in_dtype), None, None, None


def _flat_logits(logits: torch.Tensor) -> torch.Tensor:
    """(B, K, X, Y, Z) -> (B, K, N), N = X Y Z, a view in either memory layout (plain or channels-last)."""
    B, K = logits.shape[:2]
    if logits.dim() == 5 and logits.is_contiguous(memory_format=torch.channels_last_3d):
        return logits.permute(0, 2, 3, 4, 1).reshape(B, -1, K).transpose(1, 2)     # strides (N K, 1, K)
    return logits.reshape(B, K, -1)


def softmax_stats(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None) -> dict:
    """The sums all three SSC terms are made of (module docstring), over the non-255 voxels.

    logits (B, K, X, Y, Z) in any memory layout, target (B, X, Y, Z) int64; ``weight`` (K,)
    per-class CE weights (None: no CE sum, ce_num = 0). Returns {"ce_num", "ce_den"
    (sum of the weights), "P" (K,), "I" (K,), "T" (K,) target counts, "M" valid voxels}."""
    K = logits.shape[1]
    t = target.reshape(target.shape[0], -1)                                # (B, N)
    valid = t != IGNORE
    y = torch.where(valid, t, torch.zeros_like(t))                         # (B, N) ignored -> class 0, masked out
    dt = torch.float32 if logits.dtype in (torch.float16, torch.bfloat16) else logits.dtype
    m = valid.to(dt)
    T = torch.bincount(y.reshape(-1), weights=m.reshape(-1), minlength=K).to(dt)[:K]   # (K,) target counts
    if weight is None:
        wn = torch.zeros_like(m)
    else:
        wn = weight.to(device=logits.device, dtype=dt)[y] * m              # (B, N)
    ce_num, P, I = _SoftmaxStats.apply(_flat_logits(logits), y, m, wn)
    return {"ce_num": ce_num, "ce_den": wn.sum(), "P": P, "I": I, "T": T, "M": m.sum()}


def _ce_from(st: dict) -> torch.Tensor:
    return st["ce_num"] / st["ce_den"]


def _sem_scal_from(st: dict) -> torch.Tensor:
    P, I, T, M = st["P"], st["I"], st["T"], st["M"]
    present = T > 0                                                        # classes in the target
    if not present.any():
        return P.sum() * 0.0
    P, I, T = P[present], I[present], T[present]                           # (K',)
    neg = M - T                                                            # sum (1 - t)
    safe = lambda v: torch.where(v > 0, v, torch.ones_like(v))             # noqa: E731  (term skipped when v == 0)
    precision = I / safe(P)
    recall = I / safe(T)
    spec = (M - P - T + I) / safe(neg)                                     # sum (1 - p)(1 - t) / sum (1 - t)
    per_class = (P > 0) * _bce_one(precision) + (T > 0) * _bce_one(recall) + (neg > 0) * _bce_one(spec)
    return per_class.mean()


def _geo_scal_from(st: dict) -> torch.Tensor:
    P0, I0, T0, M = st["P"][0], st["I"][0], st["T"][0], st["M"]
    occ_sum = M - P0                                                       # sum of p(occupied) = 1 - p_empty
    n_occ = M - T0                                                         # occupied target voxels
    inter = n_occ - (P0 - I0)                                              # sum over occupied targets of 1 - p_empty
    precision = inter / occ_sum
    recall = inter / n_occ
    spec = I0 / T0                                                         # empty targets: mean p_empty
    return _bce_one(precision) + _bce_one(recall) + _bce_one(spec)


def weighted_ce(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """logits (B, K, X, Y, Z), target (B, X, Y, Z) int64 with 255 ignored -> scalar
    (= ``F.cross_entropy(logits, target, weight, ignore_index=255)``)."""
    if weight is None:
        weight = torch.as_tensor(CLASS_WEIGHTS, dtype=torch.float64)
    return _ce_from(softmax_stats(logits, target, weight))


def sem_scal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MonoScene's semantic scene-class affinity loss (over the classes present in the target)."""
    return _sem_scal_from(softmax_stats(logits, target))


def geo_scal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MonoScene's geometric scene-class affinity loss (occupied vs empty)."""
    return _geo_scal_from(softmax_stats(logits, target))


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
    lo, hi = target.aminmax()
    K = logits.shape[1]
    if lo < 0 or hi > IGNORE or (hi >= K and torch.bincount(target.reshape(-1), minlength=IGNORE + 1)[K:IGNORE].any()):
        bad = (target != IGNORE) & ((target < 0) | (target >= K))
        raise ValueError(f"batch['target']: ids must be in 0..{K - 1} or 255, got {target[bad][0].item()}")
    terms = {}
    if w.ce or w.sem_scal or w.geo_scal:                                   # one pass over the logits for all three
        cw = None
        if w.ce:
            cw = torch.as_tensor(CLASS_WEIGHTS if class_weights is None else class_weights, dtype=torch.float64)
        st = softmax_stats(logits, target, cw)
        if w.ce:
            terms["ce"] = w.ce * _ce_from(st)
        if w.sem_scal:
            terms["sem_scal"] = w.sem_scal * _sem_scal_from(st)
        if w.geo_scal:
            terms["geo_scal"] = w.geo_scal * _geo_scal_from(st)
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
