"""Box tokens, deformable 3D cross-attention and box fusion into the U-Net latent
(paper Sec. III-C, Eq. 2; setting II of Table II).

The paper says: each box kept by NMS is encoded by an MLP into a query q; for q, K
sampling points in the latent space at a base position p plus learned offsets dp_k;
Output(q) = sum_k A_k V(p + dp_k) (Eq. 2), A_k attention weights, V the value function on
the latent; the output is fused into the latent of the 3D completion U-Net "via
additional convolutional layers or residual fusion". Setting II replaces the attention by
a spatial concatenation: each box's feature (after an MLP) is concatenated with the latent
along channels, and convolutions fuse them.

Conventions: ``latent`` is the U-Net feature the fusion writes into, (B, C, X, Y, Z) in the
LiDAR frame with the scene volume's origin and extent; its voxel size is the module's
``latent_voxel_size``, its shape is read from the tensor, so the same module works on any
U-Net level. We chose (the paper says "the latent space"): the level is
``cfg.fusion.level`` (unet3d: 1 lifting grid, 2 its half, 3 the latent). At lite the
latent has 16 x 16 x 2 voxels of 3.2 m, where a car is 1.4 x 0.6 voxels and 16 % of the
initial sampling points of cars lie entirely outside the 2-voxel-high grid; the lite
preset fuses at level 2 (32 x 32 x 4 voxels of 1.6 m, a car ~3 x 1 voxels, 9 % outside);
the full preset's latent already has 1.6 m voxels and is used as the paper says.
Boxes (n, 7) = [x, y, z, l, w, h, yaw] in metres. Normalised latent coordinates (ref_points, sampling
locations) follow ``grid_sample(align_corners=False)``: -1 and +1 are the outer faces of
the grid, so u = 2 (p - origin) / (dims * voxel_size) - 1, ordered (x, y, z).

The paper does not say, we chose (and why):
  * M heads (Deformable-DETR), each with its own K points, offsets and softmax weights
    over its K points, value projection by a 1x1x1 conv, output projection; offsets are
    predicted in latent voxels (so the same init works at any grid) and initialised, as
    Deformable-DETR, to fixed directions (a Fibonacci sphere) with radii up to
    ``offset_scale`` voxels; attention weights start uniform. Trilinear sampling with
    zeros outside the grid.
  * The query is MLP(b) with b's position normalised to [-1, 1] over the scene and
    log sizes; the token written back is q + Output(q) (the residual of a transformer
    block), so both "complete query information" and sampled latent features reach the
    latent.
  * Fusion = splat + conv + residual: every token is written onto the latent voxels of
    its box footprint (box enlarged by ``footprint_margin`` metres; per voxel, the fraction
    of 4 x 4 BEV sub-points inside the rotated rectangle times the fraction of the voxel's
    height the box covers, so a 4.5 m car still touches a 3.2 m voxel grid); where the
    summed footprint exceeds 1 the splat is divided by it (overlapping boxes averaged),
    below 1 the weights add up. latent' = latent + occ * conv([latent, splat]), occ = the
    summed footprint clipped to 1: voxels outside every footprint, and samples with zero
    boxes, are left exactly as they were. The last conv is zero-initialised (the fusion
    starts as the identity: stage 3 starts from the prediction of the backbone as stage 2
    left it, which stage 2 trains too, cfg.train.stage2_backbone).
  * Setting II uses the same MLP, splat, conv and masked residual, without attention.
Depends on torch and math only.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


# --------------------------------------------------------------------------- attention core
def deformable_attention_core(value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Vectorised Eq. 2. value (B, M, Dh, X, Y, Z); locations (B, Q, M, K, 3) normalised
    (x, y, z) in [-1, 1] (align_corners=False; outside -> zeros); weights (B, Q, M, K).
    Returns (B, Q, M * Dh): sum_k A_k V(p + dp_k) per head, heads concatenated."""
    B, M, Dh, X, Y, Z = value.shape
    Q, K = locations.shape[1], locations.shape[3]
    v = value.reshape(B * M, Dh, X, Y, Z)                     # (B*M, Dh, D=X, H=Y, W=Z)
    grid = locations.permute(0, 2, 1, 3, 4).reshape(B * M, Q, K, 1, 3)   # (B*M, Q, K, 1, 3)
    grid = grid.flip(-1)                                      # grid_sample wants (W, H, D) = (z, y, x)
    s = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # (B*M, Dh, Q, K, 1)
    s = s.reshape(B, M, Dh, Q, K)
    w = weights.permute(0, 2, 1, 3)[:, :, None]               # (B, M, 1, Q, K)
    out = (s * w).sum(-1)                                     # (B, M, Dh, Q)
    return out.permute(0, 3, 1, 2).reshape(B, Q, M * Dh)      # (B, Q, M*Dh)


def deformable_attention_reference(value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Slow, obviously correct version of ``deformable_attention_core``: loops over every
    sample, query, head and point, with explicit trilinear interpolation between the 8
    neighbouring voxel centres (voxel i's centre sits at u = (2 i + 1) / dims - 1)."""
    B, M, Dh, X, Y, Z = value.shape
    Q, K = locations.shape[1], locations.shape[3]
    dims = (X, Y, Z)
    rows = []
    for b in range(B):
        qs = []
        for q in range(Q):
            heads = []
            for m in range(M):
                acc = value.new_zeros(Dh)
                for k in range(K):
                    # continuous voxel index: u = -1 -> -0.5, u = +1 -> dims - 0.5
                    c = [((locations[b, q, m, k, a] + 1) * dims[a] - 1) / 2 for a in range(3)]
                    i0 = [int(math.floor(float(ci.detach()))) for ci in c]
                    sample = value.new_zeros(Dh)
                    for dx in (0, 1):
                        for dy in (0, 1):
                            for dz in (0, 1):
                                idx = (i0[0] + dx, i0[1] + dy, i0[2] + dz)
                                if not all(0 <= idx[a] < dims[a] for a in range(3)):
                                    continue              # zeros padding
                                wt = 1.0
                                for a, d in enumerate((dx, dy, dz)):
                                    f = c[a] - i0[a]
                                    wt = wt * (f if d else 1 - f)
                                sample = sample + wt * value[b, m, :, idx[0], idx[1], idx[2]]
                    acc = acc + weights[b, q, m, k] * sample
                heads.append(acc)
            qs.append(torch.cat(heads))
        rows.append(torch.stack(qs) if qs else value.new_zeros(0, M * Dh))
    return torch.stack(rows)                                  # (B, Q, M*Dh)


def _fibonacci_directions(n: int) -> torch.Tensor:
    """n unit vectors spread over the sphere (n, 3)."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    phi = torch.acos(1 - 2 * i / n)
    theta = math.pi * (1 + 5 ** 0.5) * i
    return torch.stack([torch.cos(theta) * torch.sin(phi), torch.sin(theta) * torch.sin(phi), torch.cos(phi)], -1).float()


class DeformableBoxAttention(nn.Module):
    """Multi-head deformable cross-attention of box queries into a 3D volume (Eq. 2).

    forward(queries (B, Q, dim), query_mask (B, Q) bool, ref_points (B, Q, 3) normalised
    latent coords (x, y, z), value (B, C, X, Y, Z)) -> (B, Q, dim); masked queries give 0.
    ``return_sampling=True`` also returns locations (B, Q, M, K, 3) and weights (B, Q, M, K).
    """

    def __init__(self, *, dim: int, heads: int = 4, points: int = 8, value_channels: int | None = None,
                 offset_scale: float = 2.0):
        super().__init__()
        assert dim % heads == 0, f"dim={dim} must be divisible by heads={heads}"
        self.dim, self.heads, self.points = dim, heads, points
        self.value_proj = nn.Conv3d(value_channels or dim, dim, 1)
        self.sampling_offsets = nn.Linear(dim, heads * points * 3)   # in latent voxels
        self.attention_weights = nn.Linear(dim, heads * points)
        self.output_proj = nn.Linear(dim, dim)
        nn.init.zeros_(self.sampling_offsets.weight)
        radii = offset_scale * (torch.arange(points, dtype=torch.float32) + 1) / points      # (K,)
        dirs = _fibonacci_directions(heads * points).reshape(heads, points, 3)              # (M, K, 3)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_((dirs * radii[None, :, None]).reshape(-1))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)

    def forward(self, queries, query_mask, ref_points, value, *, use_reference: bool = False,
                return_sampling: bool = False):
        B, Q, D = queries.shape
        _, C, X, Y, Z = value.shape
        M, K = self.heads, self.points
        if D != self.dim or ref_points.shape != (B, Q, 3) or query_mask.shape != (B, Q) or value.shape[0] != B:
            raise ValueError(f"DeformableBoxAttention: queries {tuple(queries.shape)} (B, Q, {self.dim}), "
                             f"query_mask {tuple(query_mask.shape)} (B, Q), ref_points {tuple(ref_points.shape)} "
                             f"(B, Q, 3), value {tuple(value.shape)} (B, C, X, Y, Z) do not agree")
        v = self.value_proj(value).reshape(B, M, D // M, X, Y, Z)             # (B, M, Dh, X, Y, Z)
        off = self.sampling_offsets(queries).reshape(B, Q, M, K, 3)           # voxels (x, y, z)
        off = off * (2.0 / value.new_tensor([X, Y, Z]))                       # -> normalised units
        loc = ref_points[:, :, None, None, :] + off                            # (B, Q, M, K, 3)
        A = torch.softmax(self.attention_weights(queries).reshape(B, Q, M, K), dim=-1)   # (B, Q, M, K)
        core = deformable_attention_reference if use_reference else deformable_attention_core
        out = self.output_proj(core(v, loc, A))                               # (B, Q, dim)
        out = out * query_mask[..., None].to(out.dtype)
        return (out, loc, A) if return_sampling else out


# --------------------------------------------------------------------------- boxes -> latent
class BoxTokenizer(nn.Module):
    """MLP(b) -> query (.., dim). b (.., box_dim) = [p (3), s (3), sin, cos, c (C), o] (the
    paper's box vector); p is normalised to [-1, 1] over the scene, s enters as log s."""

    def __init__(self, *, box_dim: int, dim: int, hidden: int = 64, grid_origin=(0.0, -25.6, -2.0),
                 grid_size=(51.2, 51.2, 6.4)):
        super().__init__()
        assert box_dim >= 8, "box_dim must hold at least [p (3), s (3), sin, cos]"
        self.box_dim = box_dim
        self.register_buffer("origin", torch.tensor(grid_origin, dtype=torch.float32), persistent=False)
        self.register_buffer("size", torch.tensor(grid_size, dtype=torch.float32), persistent=False)
        self.mlp = nn.Sequential(nn.Linear(box_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, dim))

    def forward(self, b: torch.Tensor) -> torch.Tensor:
        if b.shape[-1] != self.box_dim:
            raise ValueError(f"BoxTokenizer: box vectors must have {self.box_dim} entries, got {tuple(b.shape)}")
        p = 2 * (b[..., :3] - self.origin) / self.size - 1    # (.., 3) in [-1, 1] inside the scene
        s = torch.log(b[..., 3:6].clamp(min=1e-3))            # (.., 3)
        return self.mlp(torch.cat([p, s, b[..., 6:]], dim=-1))


def box_footprint(boxes: torch.Tensor, dims, grid_origin, voxel_size: float, margin: float = 0.5,
                  sub: int = 4) -> torch.Tensor:
    """Soft footprint of boxes (n, 7) on a voxel grid -> (n, X, Y, Z) in [0, 1]: the fraction
    of sub x sub BEV sub-points of each voxel inside the rotated box enlarged by ``margin``
    (metres, each side), times the fraction of the voxel's height inside [z - h/2 - margin,
    z + h/2 + margin]."""
    X, Y, Z = dims
    n = boxes.shape[0]
    dev, dt = boxes.device, boxes.dtype
    o = [float(v) for v in grid_origin]
    fine = (torch.arange(sub, device=dev, dtype=dt) + 0.5) / sub                  # (sub,) in a voxel
    px = o[0] + (torch.arange(X, device=dev, dtype=dt)[:, None] + fine[None]).reshape(-1) * voxel_size  # (X*sub,)
    py = o[1] + (torch.arange(Y, device=dev, dtype=dt)[:, None] + fine[None]).reshape(-1) * voxel_size  # (Y*sub,)
    dx = px[None, :, None] - boxes[:, 0, None, None]          # (n, X*sub, 1)
    dy = py[None, None, :] - boxes[:, 1, None, None]          # (n, 1, Y*sub)
    c, s = torch.cos(boxes[:, 6])[:, None, None], torch.sin(boxes[:, 6])[:, None, None]
    lx = c * dx + s * dy                                      # (n, X*sub, Y*sub) box frame
    ly = -s * dx + c * dy
    inside = ((lx.abs() <= boxes[:, 3, None, None] / 2 + margin)
              & (ly.abs() <= boxes[:, 4, None, None] / 2 + margin)).to(dt)
    bev = inside.reshape(n, X, sub, Y, sub).mean(dim=(2, 4))  # (n, X, Y)
    z0 = o[2] + torch.arange(Z, device=dev, dtype=dt) * voxel_size                # (Z,) voxel bottoms
    lo = (boxes[:, 2] - boxes[:, 5] / 2 - margin)[:, None]    # (n, 1)
    hi = (boxes[:, 2] + boxes[:, 5] / 2 + margin)[:, None]
    zf = ((torch.minimum(hi, z0 + voxel_size) - torch.maximum(lo, z0)).clamp(min=0) / voxel_size)  # (n, Z)
    return bev[..., None] * zf[:, None, None, :]              # (n, X, Y, Z)


def _pad_boxes(latent, boxes, feats, name: str):
    """Lists of B (n_b, 7) / (n_b, D) -> padded (B, Q, 7), (B, Q, D), mask (B, Q); Q = max n_b."""
    B = latent.shape[0]
    if len(boxes) != B or len(feats) != B:
        raise ValueError(f"{name}: expected {B} box tensors and {B} feature tensors, got {len(boxes)} and {len(feats)}")
    D = None
    for i, (b, f) in enumerate(zip(boxes, feats)):
        if b.dim() != 2 or b.shape[1] != 7 or f.dim() != 2 or f.shape[0] != b.shape[0]:
            raise ValueError(f"{name}: boxes[{i}] {tuple(b.shape)} must be (n, 7) and box_feats[{i}] "
                             f"{tuple(f.shape)} (n, D) with the same n")
        if b.numel() and (not torch.isfinite(b).all() or (b[:, 3:6] <= 0).any()):
            raise ValueError(f"{name}: boxes[{i}] has non-finite values or non-positive sizes")
        D = f.shape[1] if D is None else D
    Q = max(b.shape[0] for b in boxes)
    pb = latent.new_zeros(B, Q, 7)
    pb[..., 3:6] = 1.0                                        # harmless padding sizes
    pf = latent.new_zeros(B, Q, D)
    mask = torch.zeros(B, Q, dtype=torch.bool, device=latent.device)
    for i, (b, f) in enumerate(zip(boxes, feats)):
        n = b.shape[0]
        pb[i, :n], pf[i, :n], mask[i, :n] = b.to(pb), f.to(pf), True
    return pb, pf, mask


def _conv_block(c_in: int, c_out: int, zero_init: bool) -> nn.Sequential:
    block = nn.Sequential(nn.Conv3d(c_in, c_out, 3, padding=1, bias=False), nn.GroupNorm(min(8, c_out), c_out),
                          nn.ReLU(inplace=True), nn.Conv3d(c_out, c_out, 1))
    if zero_init:
        nn.init.zeros_(block[-1].weight)
        nn.init.zeros_(block[-1].bias)
    return block


class _SplatFusion(nn.Module):
    """Shared part of both settings: footprints, splat, conv on [latent, splat], masked residual."""

    def __init__(self, *, latent_channels, dim, grid_origin, latent_voxel_size, footprint_margin, zero_init):
        super().__init__()
        self.grid_origin, self.voxel_size = tuple(float(v) for v in grid_origin), float(latent_voxel_size)
        self.margin = float(footprint_margin)
        self.fuse = _conv_block(latent_channels + dim, latent_channels, zero_init)

    def splat(self, latent, boxes, tokens, mask):
        """tokens (B, Q, D) on footprints of boxes (B, Q, 7) -> splat (B, D, X, Y, Z), occ (B, 1, X, Y, Z)."""
        B, C, X, Y, Z = latent.shape
        Q = boxes.shape[1]
        w = box_footprint(boxes.reshape(B * Q, 7), (X, Y, Z), self.grid_origin, self.voxel_size, self.margin)
        w = w.reshape(B, Q, X, Y, Z) * mask[:, :, None, None, None].to(w.dtype)    # (B, Q, X, Y, Z)
        total = w.sum(1)                                      # (B, X, Y, Z)
        splat = torch.einsum("bqd,bqxyz->bdxyz", tokens, w) / total.clamp(min=1.0)[:, None]  # averaged where the sum > 1
        return splat, total.clamp(max=1.0)[:, None]

    def residual(self, latent, splat, occ):
        return latent + occ * self.fuse(torch.cat([latent, splat], dim=1))   # (B, C, X, Y, Z)


class BoxFusion(_SplatFusion):
    """Setting I: BoxTokenizer -> DeformableBoxAttention into the latent -> splat + conv + residual.

    forward(latent (B, C, X, Y, Z), boxes list of B (n_b, 7), box_feats list of B (n_b, box_dim))
    -> latent' (B, C, X, Y, Z); zero boxes everywhere returns ``latent`` itself.
    """

    def __init__(self, *, latent_channels: int, box_dim: int, dim: int = 48, heads: int = 4, points: int = 8,
                 hidden: int = 64, grid_origin=(0.0, -25.6, -2.0), grid_size=(51.2, 51.2, 6.4),
                 latent_voxel_size: float = 3.2, footprint_margin: float = 0.5, offset_scale: float = 2.0,
                 zero_init: bool = True):
        super().__init__(latent_channels=latent_channels, dim=dim, grid_origin=grid_origin,
                         latent_voxel_size=latent_voxel_size, footprint_margin=footprint_margin, zero_init=zero_init)
        self.tokenizer = BoxTokenizer(box_dim=box_dim, dim=dim, hidden=hidden, grid_origin=grid_origin, grid_size=grid_size)
        self.attn = DeformableBoxAttention(dim=dim, heads=heads, points=points, value_channels=latent_channels,
                                           offset_scale=offset_scale)

    def forward(self, latent, boxes, box_feats, *, use_reference: bool = False):
        pb, pf, mask = _pad_boxes(latent, boxes, box_feats, "BoxFusion")
        if not mask.any():
            return latent                                     # zero boxes: exactly the input
        B, C, X, Y, Z = latent.shape
        q = self.tokenizer(pf)                                # (B, Q, dim) box queries
        extent = latent.new_tensor([X, Y, Z]) * self.voxel_size
        ref = 2 * (pb[..., :3] - latent.new_tensor(self.grid_origin)) / extent - 1  # (B, Q, 3) normalised
        out = self.attn(q, mask, ref, latent, use_reference=use_reference)    # (B, Q, dim) Eq. 2
        tokens = (q + out) * mask[..., None].to(q.dtype)      # (B, Q, dim)
        splat, occ = self.splat(latent, pb, tokens, mask)
        return self.residual(latent, splat, occ)


class ConcatBoxFusion(_SplatFusion):
    """Setting II (Table II): MLP(b) splatted on the box footprints, concatenated with the
    latent along channels, conv, masked residual. Same forward signature as BoxFusion."""

    def __init__(self, *, latent_channels: int, box_dim: int, dim: int = 48, hidden: int = 64,
                 grid_origin=(0.0, -25.6, -2.0), grid_size=(51.2, 51.2, 6.4), latent_voxel_size: float = 3.2,
                 footprint_margin: float = 0.5, zero_init: bool = True):
        super().__init__(latent_channels=latent_channels, dim=dim, grid_origin=grid_origin,
                         latent_voxel_size=latent_voxel_size, footprint_margin=footprint_margin, zero_init=zero_init)
        self.tokenizer = BoxTokenizer(box_dim=box_dim, dim=dim, hidden=hidden, grid_origin=grid_origin, grid_size=grid_size)

    def forward(self, latent, boxes, box_feats):
        pb, pf, mask = _pad_boxes(latent, boxes, box_feats, "ConcatBoxFusion")
        if not mask.any():
            return latent
        tokens = self.tokenizer(pf) * mask[..., None].to(latent.dtype)        # (B, Q, dim)
        splat, occ = self.splat(latent, pb, tokens, mask)
        return self.residual(latent, splat, occ)
