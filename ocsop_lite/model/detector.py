"""BEV heatmap detection head on the lifted 3D features (paper Sec. III-B, Eq. 1).

The paper says: F3D (C', D', H', W') is average-pooled along the vertical axis into a BEV
map, a shallow 2D CNN extracts features, a dense objectness heatmap H (1, H', W') gives
object-centre likelihoods; at the top-K peaks two independent 2-layer MLPs regress the
box (centre, size, orientation as sin/cos) and predict objectness and class
probabilities. Box vector b = [p (3), s (3), sin, cos, c (C), o]. A candidate is
positive within 1 m of a ground-truth centre, negative beyond 2 m, ignored in between.
L_det = L_obj (cross-entropy, positives + negatives) + L_reg (Smooth L1 with
per-component weights, positives) + L_cls (multi-class cross-entropy, positives).

Conventions: f3d (B, C, X', Y', Z') in the LiDAR frame (X' forward, Y' left, Z' up).
BEV map (B, C, X', Y'); cell (i, j) centre = grid_origin[:2] + (idx + 0.5) * cell_size
(lite: 64 x 64 cells of 0.8 m from (0, -25.6)). Boxes (n, 7) = [x, y, z, l, w, h, yaw].

The paper does not say, we chose (and why):
  * Heatmap supervision: CenterPoint's Gaussian focal loss (CenterNet's penalty-reduced
    focal loss, alpha 2, beta 4, normalised by the number of objects), a Gaussian per
    object at its centre cell with CenterNet's radius for min-overlap 0.1 in cells
    (sigma = (2r + 1) / 6, floored at ``heatmap_min_sigma``), and the heatmap bias
    initialised to -2.19 (prior 0.1). This is the best-established way to train a dense
    centre heatmap; the paper's L_obj acts on the candidates, not on the map.
  * Peaks: sigmoid heatmap, 3x3 max-pool equality (local-maximum suppression, CenterNet),
    top-K over the X' Y' cells (ties broken by the lower flat index x * Y' + y).
  * Candidate features: the BEV features at the peak cell (B, K, C_bev), one vector per
    candidate, fed to both MLPs.
  * Regression targets (box_reg, 8 numbers): [dx, dy] centre offset from the peak-cell
    centre in cells, z - z_ref in metres, log(l), log(w), log(h) (plain log size, no class
    anchors: the regression MLP does not know the class), sin(yaw), cos(yaw).
    Decoding takes atan2(sin, cos) and clamps log sizes to [-4, 4].
  * Objectness: one logit with binary cross-entropy (= 2-class cross-entropy on the logit
    difference); classes: softmax cross-entropy over ``num_classes`` logits.
  * Assignment uses BEV distance between the peak-cell centre and GT centres (peaks have
    no height), nearest GT wins; exactly 1 m counts as positive, exactly 2 m as ignored.
  * Training trick (``forward(f3d, gt_boxes=...)``): the GT centre cells replace the
    lowest-ranked peaks, so that both MLPs see positives from the first step, when the
    heatmap is still flat. At most K GT cells are inserted (documented clipping);
    duplicates of a peak already in the set are not inserted twice.
  * detection_loss returns the four unweighted terms; the trainer applies cfg.loss.det_*.
  * ``bev_pool="heights"`` (a diagnostic we added, not the paper; default "mean", the paper):
    instead of averaging F3D over its Z' layers, the BEV CNN reads them all, stacked as
    channels (C * Z' inputs, channel c * Z' + z holding layer z of channel c). The mean keeps
    only what a column holds on average; the stack lets the first convolution weigh each
    height (where a car's roof is, where the road is). See ``bev_input`` and docs/chain.md.
Depends on torch only.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

HEATMAP_BIAS = -2.19          # CenterNet / CenterPoint: sigmoid(-2.19) = 0.1
BEV_POOLS = ("mean", "heights")   # how F3D's Z' layers become the BEV map (module doc)


def bev_input(f3d: torch.Tensor, pool: str = "mean") -> torch.Tensor:
    """F3D (B, C, X', Y', Z') -> the BEV CNN's input: (B, C, X', Y') the mean over Z' ("mean",
    the paper), or (B, C * Z', X', Y') every layer as a channel, channel c * Z' + z = layer z of
    channel c ("heights")."""
    if pool == "mean":
        return f3d.mean(dim=4)                                # (B, C, X', Y'): average pooling over Z'
    if pool == "heights":
        B, C, X, Y, Z = f3d.shape
        return f3d.permute(0, 1, 4, 2, 3).reshape(B, C * Z, X, Y)   # (B, C, Z', X', Y') -> (B, C * Z', X', Y')
    raise ValueError(f"bev_pool must be one of {BEV_POOLS}, got {pool!r}")


def _check_gt(gt_boxes, gt_labels, B: int, num_classes: int):
    if len(gt_boxes) != B or len(gt_labels) != B:
        raise ValueError(f"gt_boxes/gt_labels: expected lists of {B} tensors, got {len(gt_boxes)} and {len(gt_labels)}")
    for i, (b, l) in enumerate(zip(gt_boxes, gt_labels)):
        if b.dim() != 2 or b.shape[1] != 7:
            raise ValueError(f"gt_boxes[{i}]: expected (n, 7) [x, y, z, l, w, h, yaw], got {tuple(b.shape)}")
        if l.shape != (b.shape[0],):
            raise ValueError(f"gt_labels[{i}]: expected ({b.shape[0]},), got {tuple(l.shape)}")
        if b.numel() and not torch.isfinite(b).all():
            raise ValueError(f"gt_boxes[{i}]: non-finite values (NaN/inf)")
        if b.numel() and (b[:, 3:6] <= 0).any():
            raise ValueError(f"gt_boxes[{i}]: non-positive box size (l, w, h)")
        if l.numel() and ((l < 0) | (l >= num_classes)).any():
            raise ValueError(f"gt_labels[{i}]: labels must be in [0, {num_classes}), got {l.tolist()}")


# --------------------------------------------------------------------------- pure functions
def extract_peaks(heatmap_logits: torch.Tensor, k: int, kernel: int = 3):
    """Top-k local maxima of a heatmap (B, 1, X, Y) -> (scores (B, k) probabilities,
    peaks (B, k, 2) long cells (ix, iy)). Non-maxima are zeroed before the top-k, so with
    fewer than k local maxima the rest are zero-score cells."""
    B, _, X, Y = heatmap_logits.shape
    if k > X * Y:
        raise ValueError(f"top_k={k} exceeds the {X}x{Y} BEV cells")
    heat = torch.sigmoid(heatmap_logits)                      # (B, 1, X, Y)
    hmax = F.max_pool2d(heat, kernel, stride=1, padding=kernel // 2)
    heat = heat * (hmax == heat)                              # keep local maxima only
    scores, flat = torch.topk(heat.reshape(B, X * Y), k, dim=1)              # (B, k)
    peaks = torch.stack([flat // Y, flat % Y], dim=-1)        # (B, k, 2) (ix, iy)
    return scores, peaks


def cell_centres(peaks: torch.Tensor, grid_origin, cell_size: float) -> torch.Tensor:
    """BEV cells (..., 2) long -> metres (..., 2): origin[:2] + (idx + 0.5) * cell_size."""
    o = torch.tensor(grid_origin[:2], dtype=torch.float32, device=peaks.device)
    return o + (peaks.float() + 0.5) * cell_size


def encode_boxes(boxes: torch.Tensor, peak_xy: torch.Tensor, cell_size: float, z_ref: float) -> torch.Tensor:
    """Boxes (..., 7) relative to candidate positions (..., 2) -> regression targets (..., 8)
    [dx, dy (cells), z - z_ref (m), log l, log w, log h, sin yaw, cos yaw]."""
    return torch.cat([(boxes[..., :2] - peak_xy) / cell_size, boxes[..., 2:3] - z_ref,
                      torch.log(boxes[..., 3:6]), torch.sin(boxes[..., 6:7]), torch.cos(boxes[..., 6:7])], dim=-1)


def decode_boxes(box_reg: torch.Tensor, peak_xy: torch.Tensor, cell_size: float, z_ref: float) -> torch.Tensor:
    """Inverse of ``encode_boxes``: (..., 8) + (..., 2) -> boxes (..., 7), yaw in (-pi, pi]."""
    xy = peak_xy + box_reg[..., :2] * cell_size
    z = box_reg[..., 2:3] + z_ref
    size = torch.exp(box_reg[..., 3:6].clamp(-4.0, 4.0))
    yaw = torch.atan2(box_reg[..., 6:7], box_reg[..., 7:8])
    return torch.cat([xy, z, size, yaw], dim=-1)


def assign_targets(peak_xy: torch.Tensor, gt_xy: torch.Tensor, pos_radius: float = 1.0, neg_radius: float = 2.0):
    """Label candidates of one sample by their BEV distance to the nearest GT centre.

    peak_xy (K, 2), gt_xy (n, 2) metres. Returns (label (K,) long: 1 positive
    (d <= pos_radius), 0 negative (d > neg_radius, or no GT), -1 ignored; matched (K,) long
    index of the nearest GT, -1 where there is no GT)."""
    K = peak_xy.shape[0]
    if gt_xy.shape[0] == 0:
        return (torch.zeros(K, dtype=torch.long, device=peak_xy.device),
                torch.full((K,), -1, dtype=torch.long, device=peak_xy.device))
    dist = torch.cdist(peak_xy.double(), gt_xy.double())      # (K, n), float64 so 1 m is 1 m
    dmin, matched = dist.min(dim=1)                           # (K,)
    label = torch.full((K,), -1, dtype=torch.long, device=peak_xy.device)
    label[dmin <= pos_radius] = 1
    label[dmin > neg_radius] = 0
    return label, matched


def gaussian_radius(l_cells: torch.Tensor, w_cells: torch.Tensor, min_overlap: float = 0.1) -> torch.Tensor:
    """CenterNet's gaussian_radius (the smallest of its three cases), in cells."""
    h, w = l_cells, w_cells
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt(b1 ** 2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + torch.sqrt(b2 ** 2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + torch.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def heatmap_targets(gt_boxes, X: int, Y: int, grid_origin, cell_size: float, min_sigma: float = 0.8) -> torch.Tensor:
    """CenterPoint Gaussian heatmap targets (B, 1, X, Y) in [0, 1]: per object
    exp(-d^2 / 2 sigma^2) around its centre cell (value exactly 1 there), max over objects.
    Centres outside the grid draw nothing."""
    out = []
    ix = torch.arange(X, dtype=torch.float32)[:, None]        # (X, 1)
    iy = torch.arange(Y, dtype=torch.float32)[None, :]        # (1, Y)
    for b in gt_boxes:
        b = b.float().cpu()
        cell = torch.floor((b[:, :2] - torch.tensor(grid_origin[:2])) / cell_size)   # (n, 2)
        inside = (cell[:, 0] >= 0) & (cell[:, 0] < X) & (cell[:, 1] >= 0) & (cell[:, 1] < Y)
        cell, b = cell[inside], b[inside]
        r = gaussian_radius(b[:, 3] / cell_size, b[:, 4] / cell_size).clamp(min=0)
        sigma = ((2 * torch.floor(r) + 1) / 6).clamp(min=min_sigma)               # (n,)
        d2 = (ix[None] - cell[:, 0, None, None]) ** 2 + (iy[None] - cell[:, 1, None, None]) ** 2  # (n, X, Y)
        g = torch.exp(-d2 / (2 * sigma[:, None, None] ** 2))
        out.append(g.amax(0) if len(b) else torch.zeros(X, Y))
    return torch.stack(out)[:, None]                          # (B, 1, X, Y)


def gaussian_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    """CenterNet penalty-reduced focal loss, logits/target (B, 1, X, Y); / max(#peaks, 1)."""
    logp = F.logsigmoid(logits)                               # log p, stable
    log1mp = F.logsigmoid(-logits)                            # log (1 - p)
    p = torch.sigmoid(logits)
    pos = target.eq(1.0).float()
    pos_loss = -(1 - p) ** alpha * logp * pos
    neg_loss = -(1 - target) ** beta * p ** alpha * log1mp * (1 - pos)
    return (pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1.0)


# --------------------------------------------------------------------------- the head
class BEVDetector(nn.Module):
    """Heatmap + top-K + two MLPs. ``forward(f3d (B, C, X', Y', Z'), gt_boxes=None) -> det``:

    heatmap (B, 1, X', Y') logits, peaks (B, K, 2) long cells (ix, iy), peak_xy (B, K, 2)
    metres (cell centres), peak_scores (B, K) heatmap probabilities (addition to the
    contract), box_reg (B, K, 8) [dx, dy, z - z_ref, log l, log w, log h, sin, cos],
    cls_logits (B, K, num_classes), obj_logits (B, K).
    """

    def __init__(self, *, in_channels: int, num_classes: int = 3, bev_channels: int = 32, bev_layers: int = 3,
                 mlp_hidden: int = 64, top_k: int = 50, grid_origin=(0.0, -25.6, -2.0), cell_size: float = 0.8,
                 z_range=(-2.0, 4.4), z_ref: float = -1.0, bev_pool: str = "mean", heights: int = 1):
        super().__init__()
        assert bev_layers >= 1 and top_k >= 1 and num_classes >= 1, "bev_layers, top_k, num_classes must be >= 1"
        if bev_pool not in BEV_POOLS:
            raise ValueError(f"bev_pool must be one of {BEV_POOLS}, got {bev_pool!r}")
        if heights < 1:
            raise ValueError(f"heights (F3D's Z' layers, read by bev_pool='heights') must be >= 1, got {heights}")
        self.bev_pool, self.heights = bev_pool, int(heights)
        self.num_classes, self.top_k = num_classes, top_k
        self.grid_origin, self.cell_size = tuple(float(v) for v in grid_origin), float(cell_size)
        self.z_range, self.z_ref = tuple(z_range), float(z_ref)   # z_ref: typical object-centre height (KITTI cars ~ -1 m)
        layers, c = [], in_channels * (self.heights if bev_pool == "heights" else 1)
        for _ in range(bev_layers):                           # shallow 2D CNN
            layers += [nn.Conv2d(c, bev_channels, 3, padding=1, bias=False),
                       nn.GroupNorm(min(8, bev_channels), bev_channels), nn.ReLU(inplace=True)]
            c = bev_channels
        self.bev_cnn = nn.Sequential(*layers)
        self.heatmap_head = nn.Sequential(nn.Conv2d(bev_channels, bev_channels, 3, padding=1), nn.ReLU(inplace=True),
                                          nn.Conv2d(bev_channels, 1, 1))
        nn.init.constant_(self.heatmap_head[-1].bias, HEATMAP_BIAS)
        self.mlp_reg = nn.Sequential(nn.Linear(bev_channels, mlp_hidden), nn.ReLU(inplace=True), nn.Linear(mlp_hidden, 8))
        self.mlp_cls = nn.Sequential(nn.Linear(bev_channels, mlp_hidden), nn.ReLU(inplace=True),
                                     nn.Linear(mlp_hidden, 1 + num_classes))

    def forward(self, f3d: torch.Tensor, gt_boxes=None) -> dict:
        if f3d.dim() != 5:
            raise ValueError(f"f3d: expected (B, C, X', Y', Z'), got {tuple(f3d.shape)}")
        B, C, X, Y, Z = f3d.shape
        if self.bev_pool == "heights" and Z != self.heights:
            raise ValueError(f"f3d: bev_pool='heights' was built for {self.heights} Z' layers, got {tuple(f3d.shape)}")
        bev = self.bev_cnn(bev_input(f3d, self.bev_pool))     # (B, Cb, X, Y)
        heatmap = self.heatmap_head(bev)                      # (B, 1, X, Y) logits
        with torch.no_grad():
            peak_scores, peaks = extract_peaks(heatmap, self.top_k)           # (B, K), (B, K, 2)
            if gt_boxes is not None:
                peaks = self._insert_gt_cells(peaks, gt_boxes, X, Y)
        flat = peaks[..., 0] * Y + peaks[..., 1]              # (B, K) flat cell index
        feats = torch.gather(bev.reshape(B, -1, X * Y), 2,
                             flat[:, None, :].expand(B, bev.shape[1], self.top_k))  # (B, Cb, K)
        feats = feats.transpose(1, 2)                         # (B, K, Cb)
        cls_out = self.mlp_cls(feats)                         # (B, K, 1 + C_det)
        peak_scores = torch.gather(torch.sigmoid(heatmap.detach()).reshape(B, X * Y), 1, flat)
        return {"heatmap": heatmap, "peaks": peaks, "peak_xy": cell_centres(peaks, self.grid_origin, self.cell_size),
                "peak_scores": peak_scores, "box_reg": self.mlp_reg(feats),
                "obj_logits": cls_out[..., 0], "cls_logits": cls_out[..., 1:]}

    def _insert_gt_cells(self, peaks, gt_boxes, X, Y):
        """Replace the lowest-ranked peaks by the GT centre cells (training trick, see module doc)."""
        peaks = peaks.clone()
        K = self.top_k
        for b, boxes in enumerate(gt_boxes):
            if boxes.numel() == 0:
                continue
            cell = torch.floor((boxes[:, :2].to(peaks.device).float()
                                - torch.tensor(self.grid_origin[:2], device=peaks.device)) / self.cell_size).long()
            inside = (cell[:, 0] >= 0) & (cell[:, 0] < X) & (cell[:, 1] >= 0) & (cell[:, 1] < Y)
            cell = torch.unique(cell[inside], dim=0)          # (m, 2)
            have = (cell[:, None, :] == peaks[b][None]).all(-1).any(1)        # already a peak
            cell = cell[~have][:K]                            # at most K cells (clipping)
            m = cell.shape[0]
            if m:
                # keep the best K - m peaks that are not GT cells, then the GT cells
                peaks[b] = torch.cat([peaks[b][:K - m], cell], dim=0)
        return peaks

    def loss(self, det: dict, gt_boxes, gt_labels, **kw) -> dict:
        """``detection_loss`` with this head's BEV geometry (grid origin, cell size, z_ref)."""
        return detection_loss(det, gt_boxes, gt_labels, grid_origin=self.grid_origin, cell_size=self.cell_size,
                              z_ref=self.z_ref, **kw)

    @torch.no_grad()
    def decode(self, det: dict) -> dict:
        """det -> boxes (B, K, 7), scores (B, K) objectness probabilities, labels (B, K) argmax
        class, vectors (B, K, 8 + C + 1) the paper's b = [p, s, sin, cos, softmax c, sigmoid o]."""
        return decode(det, cell_size=self.cell_size, z_ref=self.z_ref, z_range=self.z_range)


def decode(det: dict, *, cell_size: float, z_ref: float = -1.0, z_range=None) -> dict:
    """Pure version of ``BEVDetector.decode`` (see there); centre z clamped to z_range."""
    boxes = decode_boxes(det["box_reg"], det["peak_xy"], cell_size, z_ref)   # (B, K, 7)
    if z_range is not None:
        boxes = torch.cat([boxes[..., :2], boxes[..., 2:3].clamp(*z_range), boxes[..., 3:]], dim=-1)
    scores = torch.sigmoid(det["obj_logits"])                 # (B, K)
    probs = torch.softmax(det["cls_logits"], dim=-1)          # (B, K, C)
    sincos = F.normalize(det["box_reg"][..., 6:8], dim=-1)    # unit (sin, cos)
    vectors = torch.cat([boxes[..., :6], sincos, probs, scores[..., None]], dim=-1)   # (B, K, 8 + C + 1)
    return {"boxes": boxes, "scores": scores, "labels": probs.argmax(-1), "vectors": vectors}


# --------------------------------------------------------------------------- the loss
def detection_loss(det: dict, gt_boxes, gt_labels, *, grid_origin=(0.0, -25.6, -2.0), cell_size: float = 0.8,
                   z_ref: float = -1.0, pos_radius: float = 1.0, neg_radius: float = 2.0,
                   reg_weights=(1.0,) * 8, heatmap_min_sigma: float = 0.8, smooth_l1_beta: float = 1.0 / 9.0) -> dict:
    """Paper Eq. 1 plus the heatmap term. gt_boxes: B tensors (n_b, 7), gt_labels: B (n_b,).

    Returns unweighted scalars: det_obj (BCE over positives and negatives), det_reg
    (weighted Smooth L1 over positives, summed over the 8 components, averaged over
    positives), det_cls (CE over positives), det_heatmap (Gaussian focal loss). Terms
    without any contributing candidate are 0 (with a graph, so backward still works).
    """
    box_reg, obj, cls = det["box_reg"], det["obj_logits"], det["cls_logits"]
    B, K, C = cls.shape
    _check_gt(gt_boxes, gt_labels, B, C)
    if len(reg_weights) != 8:
        raise ValueError(f"reg_weights: expected 8 weights [dx, dy, z, log l, log w, log h, sin, cos], got {len(reg_weights)}")
    w = box_reg.new_tensor(reg_weights)
    obj_l, reg_l, cls_l, n_pos, n_obj = [], [], [], 0, 0
    for b in range(B):
        gt = gt_boxes[b].to(box_reg)
        label, matched = assign_targets(det["peak_xy"][b], gt[:, :2], pos_radius, neg_radius)   # (K,), (K,)
        used = label >= 0
        obj_l.append(F.binary_cross_entropy_with_logits(obj[b][used], label[used].float(), reduction="sum"))
        n_obj += int(used.sum())
        pos = label == 1
        if pos.any():
            target = encode_boxes(gt[matched[pos]], det["peak_xy"][b][pos], cell_size, z_ref)   # (P, 8)
            sl1 = F.smooth_l1_loss(box_reg[b][pos], target, reduction="none", beta=smooth_l1_beta)
            reg_l.append((sl1 * w).sum())
            cls_l.append(F.cross_entropy(cls[b][pos], gt_labels[b].to(cls.device)[matched[pos]], reduction="sum"))
            n_pos += int(pos.sum())
    zero = 0.0 * (box_reg.sum() + cls.sum() + obj.sum())      # keeps the graph when a term is empty
    hm = det["heatmap"]
    target = heatmap_targets(gt_boxes, hm.shape[2], hm.shape[3], grid_origin, cell_size, heatmap_min_sigma).to(hm)
    return {"det_obj": torch.stack(obj_l).sum() / max(n_obj, 1) + zero,
            "det_reg": (torch.stack(reg_l).sum() / n_pos if n_pos else 0.0) + zero,
            "det_cls": (torch.stack(cls_l).sum() / n_pos if n_pos else 0.0) + zero,
            "det_heatmap": gaussian_focal_loss(hm, target)}
