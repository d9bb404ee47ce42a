"""3D semantic completion U-Net (OC-SOP Sec. III-A; MonoScene's ``UNet3D`` for KITTI).

The paper says: the lifted 3D features "are fed into the 3D semantic completion U-Net,
which predicts the complete semantic scene, including occluded regions"; the box queries
are fused "into the latent space of the completion U-Net" (Sec. III-C), which is why
``encode`` and ``decode`` are separate here.

MonoScene's structure, which we follow (monoscene/models/unet3d_kitti.py):
  l1 = F3D (c0, lifting grid)
  l2 = Process(c0, dilations 1, 2, 3) -> Downsample(c0 -> c1)       (1/2)
  l3 = Process(c1, dilations 1, 2, 3) -> Downsample(c1 -> c2)       (1/4) = the latent
  up2 = Upsample(c2 -> c1)(l3) + l2;  up1 = Upsample(c1 -> c0)(up2) + l1
  [full: Upsample(c0 -> c0 / 2) from the lifting grid (1:2) to the output grid]
  logits = SegmentationHead(dilated 3D convs 1, 2, 3, summed, residual, 1x1 to classes)
with Bottleneck3D residual blocks (1x1x1 reduce, three factorised 3-tap convs along
z, y, x with DDR-style partial sums, 1x1x1 expand) and ConvTranspose3d upsampling.

We chose (MonoScene is our source; the paper is silent):
  * MonoScene's 3D context-prior layer (CRP) is left out, as OC-SOP does not mention it.
  * The numbers are parameters: the blocks of each Process (``process_dilations``, MonoScene
    (1, 2, 3) at both levels), the Bottleneck's reduction (MonoScene 4), the head's width
    (``head_channels``, MonoScene c0 / 2) and dilations. The lite preset uses them to fit
    a CPU (config.py says which and why; docs/model.md has the measurements).
  * **Sub-voxel head** (``head_upsample="shuffle"``, both presets' choice where the output
    grid is finer than the lifting grid, ``up_factor`` r = 2): the head runs on the lifting grid and
    its last 1x1x1 conv gives K r^3 channels, rearranged by a 3D pixel shuffle
    (``pixel_shuffle_3d``, Shi et al. 2016's sub-pixel convolution in 3D) into K classes on
    the r-times finer output grid. MonoScene's way (``"transpose"``) upsamples the features
    with one more ConvTranspose3d and runs the whole head on the output grid: at the full
    preset that head (seven 3x3x3 convs on 256 x 256 x 32) is ~90 % of the model's FLOPs;
    the sub-voxel head does the same dilated convs on 128 x 128 x 16 (8x fewer voxels) and
    still predicts every 0.2 m voxel. The shuffle conv is initialised ICNR-style (Aitken et
    al. 2017: the r^3 sub-voxels of a class share one weight vector), so it starts as the
    nearest-neighbour upsampling of an ordinary head and learns the sub-voxel detail.
  * **Fusion levels** (Sec. III-C): ``encode`` returns the latent and the two skips; level 1
    is the lifting grid (F3D, the first skip), 2 the grid after the first downsampling (the
    second skip), 3 the latent. ``feature(latent, skips, level)`` reads one and
    ``with_feature(latent, skips, level, value)`` replaces it, and ``decode`` then uses the
    replaced one. A fusion into level 1 or 2 writes into a skip, i.e. into the decoder path
    at that resolution (where a car is several voxels long); into level 3, into the latent
    that the whole decoder reads, as the paper's text.

Kernels (issue 13). PyTorch's CPU dispatch (``use_mkldnn`` in ATen's Convolution.cpp) gives
a batch-1 float conv to oneDNN only if N*C*X*Y > 20480 (the first two spatial axes), and a
kernel of size 1 in its last two axes only if it is strided, dilated or run on more than
one thread; otherwise it runs a slow reference kernel (``slow_conv3d``,
``slow_conv_dilated3d``, ``slow_conv_transpose3d``). The lite U-Net's small factorised
convs hit both rules. We chose formulations that compute the same values and always
reach oneDNN or BLAS: each 3-tap Bottleneck conv is the identical 2D conv on a free view
(``axis_conv``: (B, C, X, Y*Z) or (B, C, X*Y, Z), the size rule then counts every voxel),
each 1x1x1 conv a batched GEMM (``pointwise_conv``), the DDR's average pools a mean over
reshaped blocks (``avg_pool``; PyTorch's CPU pooling kernel was one of the slowest ops).
With these, narrow convs are cheap too (measured, docs/model.md); the lite widths are
then chosen for time and the receptive field (config.py). Every conv + BatchNorm pair sits
in an ``nn.Sequential`` applied in its order, so ``fold.fold_batchnorm`` folds them for
inference.

Shapes: x (B, c0, X', Y', Z'), latent (B, c2, X'/4, Y'/4, Z'/4), logits
(B, num_classes, r X', r Y', r Z'), r = ``up_factor``. torch only.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

LEVELS = (1, 2, 3)      # lifting grid, 1/2, 1/4 (latent)


def pixel_shuffle_3d(x: torch.Tensor, r: int) -> torch.Tensor:
    """(B, K r^3, X, Y, Z) -> (B, K, r X, r Y, r Z): channel k r^3 + (i r + j) r + l of voxel
    (x, y, z) becomes class k of the output voxel (r x + i, r y + j, r z + l) (the 3D form
    of ``torch.nn.functional.pixel_shuffle``'s order). Returns a new contiguous tensor.

    The values are those of one reshape -> permute -> reshape (``_shuffle_by_permute``); only
    the copy is done differently: as B K r^3 copies of one (X, Y, Z) block each into its
    strided place. A single 8-axis permuted copy, whose innermost output axis has r elements,
    ran at about a seventh of the machine's copy bandwidth; the blocked copy is twice as fast
    on the lite head's (1, 160, 64, 64, 8) (docs/benchmarks.md). The gradient is the inverse
    permutation (the same bytes as autograd of the permuted version; tested)."""
    B, C, X, Y, Z = x.shape
    if C % r ** 3:
        raise ValueError(f"pixel_shuffle_3d: {C} channels are not a multiple of r^3 = {r ** 3}")
    return _PixelShuffle3d.apply(x, int(r))


def _shuffle_by_permute(x: torch.Tensor, r: int) -> torch.Tensor:
    """pixel_shuffle_3d as one reshape -> permute -> reshape (its definition; the reference)."""
    B, C, X, Y, Z = x.shape
    K = C // r ** 3
    x = x.reshape(B, K, r, r, r, X, Y, Z)                      # (B, K, i, j, l, X, Y, Z)
    x = x.permute(0, 1, 5, 2, 6, 3, 7, 4)                      # (B, K, X, i, Y, j, Z, l)
    return x.reshape(B, K, X * r, Y * r, Z * r)                # (B, K, rX, rY, rZ)


def _unshuffle_by_permute(g: torch.Tensor, r: int) -> torch.Tensor:
    """The inverse of ``_shuffle_by_permute``: (B, K, rX, rY, rZ) -> (B, K r^3, X, Y, Z)."""
    B, K, Xr, Yr, Zr = g.shape
    X, Y, Z = Xr // r, Yr // r, Zr // r
    g = g.reshape(B, K, X, r, Y, r, Z, r)                      # (B, K, X, i, Y, j, Z, l)
    g = g.permute(0, 1, 3, 5, 7, 2, 4, 6)                      # (B, K, i, j, l, X, Y, Z)
    return g.reshape(B, K * r ** 3, X, Y, Z)                   # (B, K r^3, X, Y, Z)


class _PixelShuffle3d(torch.autograd.Function):
    """``_shuffle_by_permute`` with a blocked forward copy; backward = the inverse permutation."""

    @staticmethod
    def forward(ctx, x, r):
        ctx.r = r
        B, C, X, Y, Z = x.shape
        K = C // r ** 3
        out = x.new_empty(B, K, X * r, Y * r, Z * r)
        dst = out.view(B, K, X, r, Y, r, Z, r)                 # (B, K, X, i, Y, j, Z, l)
        src = x.reshape(B, K, r, r, r, X, Y, Z)                # (B, K, i, j, l, X, Y, Z)
        for b in range(B):
            for k in range(K):
                for i in range(r):
                    for j in range(r):
                        for l in range(r):
                            dst[b, k, :, i, :, j, :, l] = src[b, k, i, j, l]     # (X, Y, Z) block
        return out

    @staticmethod
    def backward(ctx, g):
        return _unshuffle_by_permute(g, ctx.r), None


def axis_conv(conv: nn.Conv3d, x: torch.Tensor) -> torch.Tensor:
    """``conv(x)`` for a Conv3d whose kernel is 3-tap along one axis (Bottleneck3D's
    factorised convs), computed as the identical Conv2d on a free view of x:
      (k, 1, 1) along X: kernel (k, 1) on (B, C, X, Y*Z) (stride / dilation along X);
      (1, 1, k) along Z: kernel (1, k) on (B, C, X*Y, Z) (stride / dilation along Z);
      (1, k, 1) along Y, stride 1: kernel (1, k) on (B, C, X, Y*Z) with dilation d Z and
      padding p Z (a step of Z in the flattened Y*Z axis is a step of 1 in Y, and the taps
      that leave [0, Y) land in the padding).
    Every (other-axes) column is convolved along its axis alone either way. PyTorch's
    batch-1 dispatch gives the 2D form to oneDNN when C X Y Z > 20480, where the 3D form
    needs C X Y > 20480 and, for (k, 1, 1), more than one thread (module docstring). Other
    convs (strided along Y, 3x3x3, grouped, ...) are called as they are."""
    k, s, d, p = conv.kernel_size, conv.stride, conv.dilation, conv.padding
    if conv.groups != 1 or conv.padding_mode != "zeros" or sum(kk > 1 for kk in k) != 1:
        return conv(x)
    B, C, X, Y, Z = x.shape
    co = conv.out_channels
    if k[0] > 1 and s[1:] == (1, 1) and p[1:] == (0, 0):                       # along X
        y = F.conv2d(x.reshape(B, C, X, Y * Z), conv.weight.reshape(co, C, k[0], 1), conv.bias,
                     (s[0], 1), (p[0], 0), (d[0], 1))                           # (B, Co, X / s, Y Z)
        return y.reshape(B, co, y.shape[2], Y, Z)
    if k[2] > 1 and s[:2] == (1, 1) and p[:2] == (0, 0):                       # along Z
        y = F.conv2d(x.reshape(B, C, X * Y, Z), conv.weight.reshape(co, C, 1, k[2]), conv.bias,
                     (1, s[2]), (0, p[2]), (1, d[2]))                           # (B, Co, X Y, Z / s)
        return y.reshape(B, co, X, Y, y.shape[3])
    if k[1] > 1 and s == (1, 1, 1) and p[0] == p[2] == 0:                      # along Y, unstrided
        y = F.conv2d(x.reshape(B, C, X, Y * Z), conv.weight.reshape(co, C, 1, k[1]), conv.bias,
                     1, (0, p[1] * Z), (1, d[1] * Z))                           # (B, Co, X, Y Z)
        return y.reshape(B, co, X, Y, Z)
    return conv(x)


def avg_pool(x: torch.Tensor, kernel) -> torch.Tensor:
    """``F.avg_pool3d(x, kernel)`` (stride = kernel, no padding, sizes divisible) as the mean
    over reshaped blocks: the same values, without PyTorch's slow CPU pooling kernel."""
    kx, ky, kz = (kernel,) * 3 if isinstance(kernel, int) else kernel
    B, C, X, Y, Z = x.shape
    if X % kx or Y % ky or Z % kz:
        return F.avg_pool3d(x, (kx, ky, kz))
    v = x.reshape(B, C, X // kx, kx, Y // ky, ky, Z // kz, kz)
    return v.mean(dim=(3, 5, 7))                                                # (B, C, X / kx, Y / ky, Z / kz)


def pointwise_conv(conv: nn.Conv3d, x: torch.Tensor) -> torch.Tensor:
    """``conv(x)`` for a 1x1x1 Conv3d (stride 1, no groups) as the matrix product
    W (Co, Ci) @ x (B, Ci, XYZ) (+ bias): BLAS on any thread count, where PyTorch runs a
    batch-1 single-thread 1x1x1 Conv3d on its reference kernel (``slow_conv3d``, an unfold
    copy and a GEMM). Other convs are called as they are."""
    if conv.kernel_size != (1, 1, 1) or conv.stride != (1, 1, 1) or conv.groups != 1 or conv.padding != (0, 0, 0):
        return conv(x)
    B, C, X, Y, Z = x.shape
    w = conv.weight.reshape(1, conv.out_channels, C).expand(B, -1, -1)           # (B, Co, Ci)
    xf = x.reshape(B, C, X * Y * Z)                                             # (B, Ci, N)
    if conv.bias is None:
        y = torch.bmm(w, xf)
    else:
        y = torch.baddbmm(conv.bias.reshape(1, -1, 1).expand(B, -1, 1), w, xf)
    return y.reshape(B, conv.out_channels, X, Y, Z)                             # (B, Co, X, Y, Z)


def conv_any(conv: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """A Conv3d through ``axis_conv`` / ``pointwise_conv`` where they apply, else as it is."""
    if isinstance(conv, nn.Conv3d):
        if conv.kernel_size == (1, 1, 1):
            return pointwise_conv(conv, x)
        return axis_conv(conv, x)
    return conv(x)


def _seq(seq: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Apply an nn.Sequential in its order, each conv through ``conv_any`` and each
    AvgPool3d through ``avg_pool`` (the same values)."""
    if not isinstance(seq, nn.Sequential):
        return seq(x)
    for m in seq:
        if isinstance(m, nn.AvgPool3d) and m.padding == 0 and (m.stride == m.kernel_size or m.stride is None):
            x = avg_pool(x, m.kernel_size)
        else:
            x = conv_any(m, x)
    return x


class Bottleneck3D(nn.Module):
    """MonoScene's Bottleneck3D (DDR): 1x1x1 -> (1,1,3), (1,3,1), (3,1,1) convs -> 1x1x1, residual.

    The inner width is max(inner_min, cout // reduction) (MonoScene: cout // 4). stride 2 downsamples (each factorised conv
    strides along its own axis, the partial sums are average-pooled to match, MonoScene's
    downsample2/3/4 without their 1x1 convs) and the shortcut becomes AvgPool3d(2) + 1x1x1
    conv, as MonoScene's ``Downsample``.
    """

    def __init__(self, cin: int, cout: int, *, dilation: int = 1, stride: int = 1, reduction: int = 4,
                 inner_min: int = 4):
        super().__init__()
        mid = max(inner_min, cout // reduction)
        d = dilation
        self.reduce = nn.Sequential(nn.Conv3d(cin, mid, 1, bias=False), nn.BatchNorm3d(mid), nn.ReLU(inplace=True))
        self.conv_z = nn.Sequential(nn.Conv3d(mid, mid, (1, 1, 3), (1, 1, stride), (0, 0, d), (1, 1, d), bias=False), nn.BatchNorm3d(mid))
        self.conv_y = nn.Sequential(nn.Conv3d(mid, mid, (1, 3, 1), (1, stride, 1), (0, d, 0), (1, d, 1), bias=False), nn.BatchNorm3d(mid))
        self.conv_x = nn.Sequential(nn.Conv3d(mid, mid, (3, 1, 1), (stride, 1, 1), (d, 0, 0), (d, 1, 1), bias=False), nn.BatchNorm3d(mid))
        self.expand = nn.Sequential(nn.Conv3d(mid, cout, 1, bias=False), nn.BatchNorm3d(cout))
        self.stride = stride
        if stride == 1 and cin == cout:
            self.short = nn.Identity()
        else:
            pool = nn.AvgPool3d(stride, stride) if stride > 1 else nn.Identity()
            self.short = nn.Sequential(pool, nn.Conv3d(cin, cout, 1, bias=False), nn.BatchNorm3d(cout))

    def forward(self, x):
        s = self.stride
        h1 = _seq(self.reduce, x)                                   # (B, mid, X, Y, Z)
        h2 = _seq(self.conv_z, h1)                                  # along Z; Z / s
        h3 = _seq(self.conv_y, F.relu(h2))                          # along Y; Y / s
        if s > 1:                                                   # MonoScene's downsample2: align h2 with h3
            h2 = avg_pool(h2, (1, s, 1))
        h3 = h3 + h2                                                # DDR partial sum
        h4 = _seq(self.conv_x, F.relu(h3))                          # along X; X / s (the convs as 2D convs, axis_conv)
        if s > 1:                                                   # downsample3 / downsample4
            h2, h3 = avg_pool(h2, (s, 1, 1)), avg_pool(h3, (s, 1, 1))
        h4 = h4 + h2 + h3
        return F.relu(_seq(self.expand, F.relu(h4)) + _seq(self.short, x))   # (B, cout, X / s, Y / s, Z / s)


class Process(nn.Sequential):
    """MonoScene's Process: Bottleneck3D blocks at constant width, one per dilation (MonoScene: 1, 2, 3)."""

    def __init__(self, c: int, dilations: Sequence[int] = (1, 2, 3), reduction: int = 4, inner_min: int = 4):
        super().__init__(*[Bottleneck3D(c, c, dilation=d, reduction=reduction, inner_min=inner_min) for d in dilations])


class Upsample(nn.Sequential):
    """MonoScene's Upsample: ConvTranspose3d(k3, s2, p1, output_padding 1) + BN + ReLU (x2)."""

    def __init__(self, cin: int, cout: int):
        super().__init__(nn.ConvTranspose3d(cin, cout, 3, 2, 1, output_padding=1, bias=False),
                         nn.BatchNorm3d(cout), nn.ReLU(inplace=True))


def subvoxel_logits(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, r: int) -> torch.Tensor:
    """``pixel_shuffle_3d(conv1x1(x, weight, bias), r)``: x (B, P, X, Y, Z), weight
    (K r^3, P, 1, 1, 1) and bias (K r^3,) of a 1x1x1 conv whose output channel
    k r^3 + (i r + j) r + l is class k at sub-voxel (i, j, l). The conv is one batched
    matrix product (B, K r^3, P) @ (B, P, XYZ) (BLAS on any thread count; PyTorch would run a
    batch-1 single-thread 1x1x1 Conv3d on its reference kernel). Returns (B, K, rX, rY, rZ),
    contiguous (the losses' softmax over the class axis is fastest on this layout)."""
    B, P, X, Y, Z = x.shape
    C = weight.shape[0]
    w = weight.reshape(C, P)
    xf = x.reshape(B, P, X * Y * Z)                                             # (B, P, N)
    if bias is not None:                                                        # bias as a constant input channel: the
        w = torch.cat([w, bias[:, None]], dim=1)                                # GEMM writes the big output once
        xf = torch.cat([xf, xf.new_ones(B, 1, X * Y * Z)], dim=1)               # (B, P + 1, N)
    y = torch.bmm(w[None].expand(B, -1, -1), xf)                                # (B, K r^3, N)
    return pixel_shuffle_3d(y.reshape(B, C, X, Y, Z), r)                        # (B, K, rX, rY, rZ)


class SegmentationHead(nn.Module):
    """MonoScene's SegmentationHead: conv0, then sum over dilations d of
    BN(conv_d(ReLU(BN(conv_d(x))))), residual, ReLU, 1x1x1 conv to classes.

    ``branch_convs`` = 1 keeps one dilated conv per branch, BN(conv_d(x)) (the plain ASPP
    of DeepLab; MonoScene: 2). ``conv0`` = False leaves conv0 out (the branches and the
    residual read the input itself; cin must equal planes). ``up`` = r > 1: the sub-voxel head, the 1x1x1 conv gives
    num_classes r^3 channels and ``pixel_shuffle_3d`` turns them into num_classes on the
    r-times finer grid (computed by ``subvoxel_logits``; module docstring); ICNR
    initialisation (all r^3 sub-voxels of a class start equal).
    """

    def __init__(self, cin: int, planes: int, num_classes: int, dilations: Sequence[int] = (1, 2, 3), up: int = 1,
                 branch_convs: int = 2, conv0: bool = True):
        super().__init__()
        if branch_convs not in (1, 2):
            raise ValueError(f"branch_convs must be 1 or 2, got {branch_convs}")
        if not conv0 and cin != planes:
            raise ValueError(f"a head without conv0 reads its input directly: cin ({cin}) must equal planes ({planes})")
        self.up = int(up)
        self.conv0 = nn.Conv3d(cin, planes, 3, padding=1) if conv0 else None

        def branch(d):
            conv = lambda: nn.Conv3d(planes, planes, 3, padding=d, dilation=d, bias=False)   # noqa: E731
            layers = [conv(), nn.BatchNorm3d(planes)]
            if branch_convs == 2:
                layers += [nn.ReLU(inplace=True), conv(), nn.BatchNorm3d(planes)]
            return nn.Sequential(*layers)

        self.branches = nn.ModuleList([branch(d) for d in dilations])
        self.classify = nn.Conv3d(planes, num_classes * self.up ** 3, 1)
        if self.up > 1:
            ref = nn.Conv3d(planes, num_classes, 1)                 # default init of an ordinary classifier
            with torch.no_grad():                                   # ICNR: weight row k r^3 + s = row k of ref
                self.classify.weight.copy_(ref.weight.repeat_interleave(self.up ** 3, dim=0))
                self.classify.bias.copy_(ref.bias.repeat_interleave(self.up ** 3))

    def forward(self, x):
        if self.conv0 is not None:
            x = F.relu(self.conv0(x))
        y = sum(branch(x) for branch in self.branches)
        h = F.relu(y + x)                                           # (B, P, X, Y, Z)
        if self.up == 1:
            return self.classify(h)                                 # (B, K, X, Y, Z)
        return subvoxel_logits(h, self.classify.weight, self.classify.bias, self.up)   # (B, K, rX, rY, rZ)


class UNet3D(nn.Module):
    """MonoScene-style completion U-Net with its levels exposed.

    ``encode(x) -> (latent, skips)``, ``decode(latent, skips) -> logits``; a fusion step
    (Sec. III-C) may replace the feature of one level between them (same shape):
    ``feature`` / ``with_feature``. ``up_factor`` r: output grid / lifting grid (1 or 2);
    ``head_upsample``: "shuffle" (sub-voxel head) or "transpose" (MonoScene) when r = 2.
    """

    def __init__(self, *, channels: Sequence[int] = (16, 32, 48), num_classes: int = 20, up_factor: int = 1,
                 head_channels: int = 0, head_dilations: Sequence[int] = (1, 2, 3),
                 process_dilations: Sequence[Sequence[int]] = ((1, 2, 3), (1, 2, 3)), reduction: int = 4,
                 head_upsample: str = "shuffle", head_branch_convs: int = 2, inner_min: int = 4,
                 head_conv0: bool = True):
        super().__init__()
        c0, c1, c2 = channels
        if up_factor not in (1, 2):
            raise ValueError(f"up_factor (output grid / lifting grid) must be 1 or 2, got {up_factor}")
        if head_upsample not in ("shuffle", "transpose"):
            raise ValueError(f"head_upsample must be 'shuffle' or 'transpose', got {head_upsample!r}")
        if len(process_dilations) != 2 or reduction < 1:
            raise ValueError(f"process_dilations needs two levels and reduction >= 1, got {process_dilations}, {reduction}")
        self.channels = (c0, c1, c2)
        self.up_factor, self.head_upsample = up_factor, head_upsample
        d1, d2 = (tuple(d) for d in process_dilations)
        bk = dict(reduction=reduction, inner_min=inner_min)
        self.process_l1 = nn.Sequential(Process(c0, d1, **bk), Bottleneck3D(c0, c1, stride=2, **bk))
        self.process_l2 = nn.Sequential(Process(c1, d2, **bk), Bottleneck3D(c1, c2, stride=2, **bk))
        self.up_l3_l2 = Upsample(c2, c1)
        self.up_l2_l1 = Upsample(c1, c0)
        head_in, head_up = c0, 1
        if up_factor == 2 and head_upsample == "transpose":         # MonoScene: features to the output grid
            self.up_l1_full = Upsample(c0, c0 // 2)
            head_in = c0 // 2
        else:
            self.up_l1_full = nn.Identity()
            head_up = up_factor
        planes = head_channels or max(4, c0 // 2)
        self.head = SegmentationHead(head_in, planes, num_classes, head_dilations, up=head_up,
                                     branch_convs=head_branch_convs, conv0=head_conv0)

    # ------------------------------------------------------------------ levels
    def level_channels(self, level: int) -> int:
        """Channels of the feature at ``level`` (1 lifting grid, 2 half, 3 latent)."""
        self._check_level(level)
        return self.channels[level - 1]

    @staticmethod
    def _check_level(level: int) -> None:
        if level not in LEVELS:
            raise ValueError(f"U-Net level must be one of {LEVELS} (1 lifting grid, 2 half, 3 latent), got {level!r}")

    def feature(self, latent, skips, level: int):
        """The feature decode reads at ``level``: skips[0] (F3D), skips[1] or the latent."""
        self._check_level(level)
        return latent if level == 3 else skips[level - 1]

    def with_feature(self, latent, skips, level: int, value):
        """(latent, skips) with the feature at ``level`` replaced by ``value`` (same shape)."""
        old = self.feature(latent, skips, level)
        if value.shape != old.shape:
            raise ValueError(f"U-Net level {level}: replacement {tuple(value.shape)} must have the shape {tuple(old.shape)}")
        if level == 3:
            return value, tuple(skips)
        new = list(skips)
        new[level - 1] = value
        return latent, tuple(new)

    # ------------------------------------------------------------------ forward
    def encode(self, x):
        l2 = self.process_l1(x)                                     # (B, c1, X'/2, Y'/2, Z'/2)
        l3 = self.process_l2(l2)                                    # (B, c2, X'/4, Y'/4, Z'/4)
        return l3, (x, l2)

    def decode(self, latent, skips):
        l1, l2 = skips
        up2 = self.up_l3_l2(latent) + l2                            # (B, c1, X'/2, Y'/2, Z'/2)
        up1 = self.up_l2_l1(up2) + l1                               # (B, c0, X', Y', Z')
        return self.head(self.up_l1_full(up1))                      # (B, classes, X, Y, Z)

    def forward(self, x):
        return self.decode(*self.encode(x))


def receptive_field(unet: UNet3D, length: int = 128) -> dict:
    """Receptive field along x, in lifting voxels, of one latent voxel and of one output
    voxel, measured: the gradient of that voxel (summed over channels) with respect to a
    random input of shape (1, c0, length, 8, 8) is non-zero exactly on the input voxels it
    depends on (eval mode, so BatchNorm does not mix voxels; a random input, so no ReLU
    sits at 0). ``length`` doubles until the field no longer touches the probe's ends.

    Theory, for comparison: a chain of convs with kernel k_l, dilation d_l and jump J_l (the
    product of the strides before it) reaches r = 1 + sum_l (k_l - 1) d_l J_l; each
    Bottleneck3D has one 3-tap conv per axis, so MonoScene's encoder, Process(1, 2, 3) +
    stride-2 block at two levels, gives 1 + 2 (1 + 2 + 3 + 1) (1 + 2) = 43.
    Returns {"latent": int, "output": int, "probe": (1, c0, length, 8, 8)}."""
    was_training = unet.training
    unet.eval()
    try:
        while True:
            g = torch.Generator().manual_seed(0)
            p = next(unet.parameters())
            probe = torch.randn(1, unet.channels[0], length, 8, 8, generator=g).to(p)
            widths = {}
            with torch.enable_grad():
                for name in ("latent", "output"):
                    x = probe.clone().requires_grad_(True)
                    latent, skips = unet.encode(x)
                    y = latent if name == "latent" else unet.decode(latent, skips)   # (1, C, n X', ...)
                    centre = y.shape[2] // 2
                    y[0, :, centre, 4 * y.shape[3] // 8, 4 * y.shape[4] // 8].sum().backward()
                    hit = (x.grad[0].abs().sum(dim=(0, 2, 3)) > 0).nonzero()[:, 0]           # (n,) x indices
                    lo, hi = int(hit.min()), int(hit.max())
                    widths[name] = (lo, hi)
            if all(lo > 0 and hi < length - 1 for lo, hi in widths.values()):
                return {"latent": widths["latent"][1] - widths["latent"][0] + 1,
                        "output": widths["output"][1] - widths["output"][0] + 1,
                        "probe": (1, unet.channels[0], length, 8, 8)}
            length *= 2
    finally:
        unet.train(was_training)
