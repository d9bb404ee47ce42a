"""Rotated box geometry and NMS for the detection branch (paper Sec. III-C, Sec. IV-A).

The paper says: after the detection head, non-maximum suppression selects the final box
proposals; objectness threshold 0.2, NMS IoU threshold 0.7 (Sec. IV, implementation
details).
The paper does not say: which IoU (BEV or 3D), whether NMS is per class, how boxes are
represented. We chose, because:
  * rotated bird's-eye-view IoU for NMS (CenterPoint, PointPillars do the same: two
    boxes on the same spot of the ground are duplicates whatever their heights);
  * class-agnostic NMS: cars, pedestrians and cyclists cannot physically overlap, and a
    candidate whose class flips between two peaks is still one object;
  * exact IoU for any rotation, vectorised over all pairs: each pair's box A is moved
    into the frame of box B, where B is the axis-aligned rectangle [-l/2, l/2] x
    [-w/2, w/2], and A's quadrilateral is clipped against B's four half-planes
    (Sutherland-Hodgman). A convex quad clipped by a convex quad has at most 8
    vertices; each clip step adds at most one, so the polygon lives in 4, 5, 6, 7, 8
    slots with a per-pair vertex count, and is compacted with a cumulative sum
    (no sort). The area is the shoelace formula. Pairs whose circumscribed circles do
    not touch are skipped (their IoU is exactly 0), which makes the typical case (boxes
    spread over a street) cheap; the worst case (every pair overlaps) still runs the
    clipping on every pair, in chunks.

Boxes: (N, 7) = [x, y, z, l, w, h, yaw], LiDAR frame (x forward, y left, z up),
geometric centre, l along the heading, yaw counter-clockwise around +z from +x, metres
and radians. Depends on torch only, so the file can be copied alone.
"""
from __future__ import annotations

import torch

_CHUNK = 1 << 17          # pairs clipped at once (memory: ~60 floats per pair per slot)


# --------------------------------------------------------------------------- checks
def check_boxes(boxes: torch.Tensor, name: str = "boxes") -> torch.Tensor:
    """Validate a box tensor (N, 7): finite, sizes > 0. Returns it unchanged."""
    if not isinstance(boxes, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor (N, 7), got {type(boxes).__name__}")
    if boxes.dim() != 2 or boxes.shape[1] != 7:
        raise ValueError(f"{name}: expected shape (N, 7) [x, y, z, l, w, h, yaw], got {tuple(boxes.shape)}")
    if not boxes.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got {boxes.dtype}")
    if boxes.numel():
        if not torch.isfinite(boxes).all():
            bad = (~torch.isfinite(boxes)).any(1).nonzero()[:, 0].tolist()
            raise ValueError(f"{name}: non-finite values (NaN/inf) in box(es) {bad[:5]}")
        if (boxes[:, 3:6] <= 0).any():
            bad = (boxes[:, 3:6] <= 0).any(1).nonzero()[:, 0].tolist()
            raise ValueError(f"{name}: non-positive size (l, w, h) in box(es) {bad[:5]}")
    return boxes


def bev_corners(boxes: torch.Tensor) -> torch.Tensor:
    """(N, 7) boxes -> (N, 4, 2) BEV corners, counter-clockwise from (+l/2, +w/2)."""
    x, y, l, w, yaw = boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4], boxes[:, 6]
    sx = boxes.new_tensor([0.5, -0.5, -0.5, 0.5])
    sy = boxes.new_tensor([0.5, 0.5, -0.5, -0.5])
    lx = l[:, None] * sx                                      # (N, 4) box frame
    ly = w[:, None] * sy
    c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
    return torch.stack([x[:, None] + c * lx - s * ly, y[:, None] + s * lx + c * ly], dim=-1)  # (N, 4, 2)


# --------------------------------------------------------------------------- clipping
def _clip_half_plane(poly: torch.Tensor, n: torch.Tensor, axis: int, sign: float, h: torch.Tensor):
    """Clip convex polygons by the half-plane sign * v[axis] <= h (Sutherland-Hodgman).

    poly (P, S, 2) with n (P,) valid vertices in slots [0, n); h (P,).
    Returns (P, S + 1, 2) and the new counts (P,).
    """
    P, S, _ = poly.shape
    slot = torch.arange(S, device=poly.device)
    valid = slot[None] < n[:, None]                           # (P, S)
    nxt_idx = torch.where(slot[None] + 1 < n[:, None], slot[None] + 1, torch.zeros_like(slot)[None])
    nxt = torch.gather(poly, 1, nxt_idx[..., None].expand(P, S, 2))          # (P, S, 2)
    d_cur = sign * poly[..., axis] - h[:, None]               # (P, S) <= 0: inside
    d_nxt = sign * nxt[..., axis] - h[:, None]
    in_cur, in_nxt = d_cur <= 0, d_nxt <= 0
    keep_v = valid & in_cur                                   # emit the vertex itself
    keep_i = valid & (in_cur != in_nxt)                       # emit the edge/plane crossing
    denom = d_cur - d_nxt
    t = d_cur / torch.where(keep_i, denom, torch.ones_like(denom))
    inter = poly + t[..., None] * (nxt - poly)                # (P, S, 2)
    inter[..., axis] = torch.where(keep_i, sign * h[:, None], inter[..., axis])  # exactly on the line
    cand = torch.stack([poly, inter], dim=2).reshape(P, 2 * S, 2)            # (P, 2S, 2) interleaved
    mask = torch.stack([keep_v, keep_i], dim=2).reshape(P, 2 * S)            # (P, 2S)
    pos = torch.cumsum(mask, dim=1) - 1                       # target slot of each kept point
    # A convex n-gon gives at most n + 1 points. Round-off (float32, near-duplicate boxes) can
    # flip the inside test of a vertex lying on the line and emit more; those extra points are
    # dropped (they sit on the clipping line, so the area changes by round-off only).
    mask = mask & (pos <= S)
    pos = torch.where(mask, pos, torch.full_like(pos, S + 1))  # dropped points -> dump slot
    out = poly.new_zeros(P, S + 2, 2)
    out.scatter_(1, pos[..., None].expand(P, 2 * S, 2), cand)               # (P, S + 2, 2)
    return out[:, :S + 1], mask.sum(1)


def _polygon_area(poly: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Shoelace area of convex polygons (P, S, 2) with n (P,) valid vertices (counter-clockwise)."""
    P, S, _ = poly.shape
    slot = torch.arange(S, device=poly.device)
    valid = slot[None] < n[:, None]
    nxt_idx = torch.where(slot[None] + 1 < n[:, None], slot[None] + 1, torch.zeros_like(slot)[None])
    nxt = torch.gather(poly, 1, nxt_idx[..., None].expand(P, S, 2))
    cross = poly[..., 0] * nxt[..., 1] - poly[..., 1] * nxt[..., 0]          # (P, S)
    return 0.5 * torch.where(valid, cross, torch.zeros_like(cross)).sum(1).abs()


def _pair_intersection_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """BEV intersection area of paired boxes a[i], b[i] (P, 7) -> (P,)."""
    out = []
    for s in range(0, a.shape[0], _CHUNK):
        ac, bc = a[s:s + _CHUNK], b[s:s + _CHUNK]
        corners = bev_corners(ac) - bc[:, None, :2]           # (P, 4, 2) relative to b's centre
        c, sn = torch.cos(bc[:, 6])[:, None], torch.sin(bc[:, 6])[:, None]
        poly = torch.stack([c * corners[..., 0] + sn * corners[..., 1],
                            -sn * corners[..., 0] + c * corners[..., 1]], dim=-1)  # (P, 4, 2) in b's frame
        n = torch.full((ac.shape[0],), 4, dtype=torch.long, device=a.device)
        hl, hw = 0.5 * bc[:, 3], 0.5 * bc[:, 4]
        for axis, sign, h in ((0, 1.0, hl), (0, -1.0, hl), (1, 1.0, hw), (1, -1.0, hw)):
            poly, n = _clip_half_plane(poly, n, axis, sign, h)  # slots 5, 6, 7, 8
        out.append(_polygon_area(poly, n))
    return torch.cat(out) if out else a.new_zeros(0)


def bev_intersection(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Exact BEV intersection areas of all pairs: a (N, 7), b (M, 7) -> (N, M) square metres."""
    N, M = a.shape[0], b.shape[0]
    inter = a.new_zeros(N, M)
    if N == 0 or M == 0:
        return inter
    ra = 0.5 * torch.sqrt(a[:, 3] ** 2 + a[:, 4] ** 2)        # circumscribed radii (N,)
    rb = 0.5 * torch.sqrt(b[:, 3] ** 2 + b[:, 4] ** 2)
    d2 = (a[:, None, 0] - b[None, :, 0]) ** 2 + (a[:, None, 1] - b[None, :, 1]) ** 2    # (N, M)
    ii, jj = torch.nonzero(d2 < (ra[:, None] + rb[None, :]) ** 2, as_tuple=True)       # candidate pairs (P,)
    sep = _separated(a[ii], b[jj])                            # exact: separating axis exists
    ii, jj = ii[~sep], jj[~sep]
    if ii.numel():
        inter[ii, jj] = _pair_intersection_area(a[ii], b[jj])
    return inter


def _separated(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Separating-axis test of paired BEV rectangles (P, 7) -> (P,) bool, True when a
    separating line exists (touching counts as separated: the intersection area is 0)."""
    d = b[:, :2] - a[:, :2]                                   # (P, 2) centre offset
    sep = torch.zeros(a.shape[0], dtype=torch.bool, device=a.device)
    dyaw = b[:, 6] - a[:, 6]
    c, s = torch.cos(dyaw).abs(), torch.sin(dyaw).abs()       # relative orientation
    for box, other, sgn in ((a, b, 1.0), (b, a, -1.0)):       # the two edge normals of each box
        cy, sy = torch.cos(box[:, 6]), torch.sin(box[:, 6])
        hl, hw, ol, ow = 0.5 * box[:, 3], 0.5 * box[:, 4], 0.5 * other[:, 3], 0.5 * other[:, 4]
        dx = (cy * d[:, 0] + sy * d[:, 1]).abs()              # offset along the box's length axis
        dy = (-sy * d[:, 0] + cy * d[:, 1]).abs()             # along its width axis
        sep |= dx >= hl + ol * c + ow * s
        sep |= dy >= hw + ol * s + ow * c
    return sep


# --------------------------------------------------------------------------- IoU
def box_iou_bev(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotated bird's-eye-view IoU, a (N, 7), b (M, 7) -> (N, M) in [0, 1]."""
    check_boxes(a, "box_iou_bev: a")
    check_boxes(b, "box_iou_bev: b")
    inter = bev_intersection(a, b)                            # (N, M)
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    union = area_a[:, None] + area_b[None, :] - inter
    return (inter / union).clamp(0.0, 1.0)


def box_iou_3d(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotated 3D IoU (boxes upright, yaw around z), a (N, 7), b (M, 7) -> (N, M)."""
    check_boxes(a, "box_iou_3d: a")
    check_boxes(b, "box_iou_3d: b")
    inter_bev = bev_intersection(a, b)                        # (N, M)
    top = torch.minimum(a[:, None, 2] + 0.5 * a[:, None, 5], b[None, :, 2] + 0.5 * b[None, :, 5])
    bot = torch.maximum(a[:, None, 2] - 0.5 * a[:, None, 5], b[None, :, 2] - 0.5 * b[None, :, 5])
    inter = inter_bev * (top - bot).clamp(min=0.0)            # (N, M)
    vol_a, vol_b = a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5]
    union = vol_a[:, None] + vol_b[None, :] - inter
    return (inter / union).clamp(0.0, 1.0)


# --------------------------------------------------------------------------- NMS
def nms_rotated(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float = 0.7) -> torch.Tensor:
    """Greedy NMS with rotated BEV IoU. boxes (N, 7), scores (N,) -> kept indices (n,) long,
    by descending score. A box is suppressed when its IoU with a kept, higher-scored box is
    above ``iou_threshold`` (strictly, as torchvision). Ties in score keep the lower index."""
    check_boxes(boxes, "nms_rotated: boxes")
    if scores.shape != (boxes.shape[0],):
        raise ValueError(f"nms_rotated: scores must be ({boxes.shape[0]},), got {tuple(scores.shape)}")
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.sort(scores, descending=True, stable=True).indices          # (N,)
    iou = box_iou_bev(boxes[order], boxes[order])             # (N, N) in score order
    over = (iou > iou_threshold).tolist()
    suppressed = [False] * len(over)
    keep = []
    for i in range(len(over)):                                # N <= top_k: a Python loop is fine
        if suppressed[i]:
            continue
        keep.append(i)
        row = over[i]
        for j in range(i + 1, len(over)):
            if row[j]:
                suppressed[j] = True
    return order[torch.tensor(keep, dtype=torch.long, device=boxes.device)]


def batched_select(boxes_list, scores_list, obj_threshold: float = 0.2, iou_threshold: float = 0.7,
                   max_boxes: int | None = None):
    """Per-sample selection: objectness > obj_threshold, then rotated NMS, then at most
    ``max_boxes`` (highest scores; documented clipping, not an error).

    boxes_list: B tensors (K_b, 7); scores_list: B tensors (K_b,) objectness probabilities.
    Returns (boxes, scores, keep): three lists of B tensors (n_b, 7), (n_b,), (n_b,) long,
    ``keep`` indexing the input rows (to gather labels or box vectors). Zero candidates or
    zero survivors give empty tensors with these shapes and the input dtypes.
    """
    if len(boxes_list) != len(scores_list):
        raise ValueError(f"batched_select: {len(boxes_list)} box tensors but {len(scores_list)} score tensors")
    out_b, out_s, out_k = [], [], []
    for i, (b, s) in enumerate(zip(boxes_list, scores_list)):
        check_boxes(b, f"batched_select: boxes[{i}]")
        if s.shape != (b.shape[0],):
            raise ValueError(f"batched_select: scores[{i}] must be ({b.shape[0]},), got {tuple(s.shape)}")
        cand = torch.nonzero(s > obj_threshold, as_tuple=True)[0]                # (c,)
        keep = cand[nms_rotated(b[cand], s[cand], iou_threshold)] if cand.numel() else cand
        if max_boxes is not None:
            keep = keep[:max_boxes]                           # already sorted by score
        out_b.append(b[keep])
        out_s.append(s[keep])
        out_k.append(keep.to(torch.long))
    return out_b, out_s, out_k
