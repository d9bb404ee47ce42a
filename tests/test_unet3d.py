"""3D U-Net: shapes (latent at 1/4 of the lifting grid, output at r x), encode/decode ==
forward, the levels a fusion may replace, the latent and the skips are live; Bottleneck3D
strides and its conv along x (a 2D conv on a view) against the Conv3d it replaces; the
sub-voxel head against a per-voxel loop (pixel-shuffle order) and its ICNR start; the
receptive field (measured == the formula for MonoScene's layout; the lite layout keeps
the latent's); the full preset end to end (its cost is the U-Net head)."""
import os

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from ocsop_lite.config import get_config
from ocsop_lite.model.ocsop import build_model
from ocsop_lite.model.unet3d import (Bottleneck3D, SegmentationHead, UNet3D, _shuffle_by_permute, _unshuffle_by_permute,
                                     avg_pool, axis_conv, pixel_shuffle_3d,
                                     pointwise_conv, receptive_field, subvoxel_logits)
from ocsop_lite.testing import fake_batch


def _lite_unet():
    cfg = get_config("lite")
    return cfg, build_model(cfg, "III").unet


def test_lite_shapes_levels_and_encode_decode():
    torch.manual_seed(0)
    cfg, net = _lite_unet()
    net.eval()
    c0, c1, c2 = cfg.unet.channels
    x = torch.randn(1, c0, *cfg.grid.lift_dims)
    with torch.no_grad():
        latent, skips = net.encode(x)
        assert latent.shape == (1, c2, *cfg.grid.latent_dims) == (1, 96, 16, 16, 2)
        assert skips[0] is x and skips[1].shape == (1, c1, *cfg.grid.level_dims(2)) == (1, 32, 32, 32, 4)
        logits = net.decode(latent, skips)
        assert logits.shape == (1, 20, *cfg.grid.dims) == (1, 20, 128, 128, 16)
        assert torch.equal(logits, net(x))
        for level in (1, 2, 3):                                  # every level reaches the output
            feat = net.feature(latent, skips, level)
            assert feat.shape[1] == net.level_channels(level) == cfg.unet.channels[level - 1]
            assert tuple(feat.shape[2:]) == cfg.grid.level_dims(level)
            lat2, skips2 = net.with_feature(latent, skips, level, feat + 1.0)
            assert torch.equal(net.feature(lat2, skips2, level), feat + 1.0)
            others = [lv for lv in (1, 2, 3) if lv != level]
            assert all(net.feature(lat2, skips2, lv) is net.feature(latent, skips, lv) for lv in others)
            assert not torch.allclose(net.decode(lat2, skips2), logits)
    with pytest.raises(ValueError, match="shape"):
        net.with_feature(latent, skips, 2, latent)
    with pytest.raises(ValueError, match="level"):
        net.feature(latent, skips, 4)


def test_lite_convs_are_at_least_16_wide_and_none_runs_a_reference_kernel():
    """Every conv on the lifting and the half grid has >= 16 input and output channels; a
    forward and a backward of the lite U-Net, on one thread, run no slow reference kernel
    (slow_conv3d, slow_conv_dilated3d, slow_conv_transpose3d) anywhere."""
    cfg, net = _lite_unet()
    net.eval()
    shapes = []
    hooks = [m.register_forward_hook(lambda m, a, o: shapes.append((m, tuple(a[0].shape))))
             for m in net.modules() if isinstance(m, (nn.Conv3d, nn.ConvTranspose3d))]
    x = torch.randn(1, cfg.unet.channels[0], *cfg.grid.lift_dims)
    with torch.no_grad():
        net(x)
    for h in hooks:
        h.remove()
    big = [(m, s) for m, s in shapes if s[2] * s[3] >= 32 * 32]          # lifting grid and half grid
    assert big and all(min(m.in_channels, m.out_channels) >= 16 for m, s in big)
    from torch.profiler import profile
    threads = torch.get_num_threads()
    torch.set_num_threads(1)                                             # PyTorch's slow paths depend on it
    try:
        net.train()
        xg = x.clone().requires_grad_(True)
        with profile() as prof:
            net(xg).square().mean().backward()
    finally:
        torch.set_num_threads(threads)
    slow = [e.key for e in prof.key_averages() if "slow" in e.key]
    assert not slow, slow


def test_up_factor_2_reaches_the_output_grid_both_ways():
    torch.manual_seed(0)
    for mode in ("shuffle", "transpose"):
        net = UNet3D(channels=(8, 16, 24), up_factor=2, head_upsample=mode).eval()
        with torch.no_grad():
            latent, skips = net.encode(torch.randn(2, 8, 16, 16, 8))
            assert latent.shape == (2, 24, 4, 4, 2)
            assert net.decode(latent, skips).shape == (2, 20, 32, 32, 16)
        assert isinstance(net.up_l1_full, nn.Identity) == (mode == "shuffle")


def test_bottleneck_strides_and_gradients():
    b = Bottleneck3D(8, 16, stride=2)
    x = torch.randn(1, 8, 8, 6, 4, requires_grad=True)
    y = b(x)
    assert y.shape == (1, 16, 4, 3, 2)
    y.sum().backward()
    assert x.grad.abs().sum() > 0
    for d in (1, 2, 3):
        assert Bottleneck3D(8, 8, dilation=d)(torch.randn(1, 8, 8, 6, 4)).shape == (1, 8, 8, 6, 4)
    assert Bottleneck3D(16, 16, reduction=1).conv_z[0].out_channels == 16
    assert Bottleneck3D(32, 32, reduction=2, inner_min=16).conv_z[0].out_channels == 16
    assert Bottleneck3D(16, 32, reduction=4, inner_min=16).conv_z[0].out_channels == 16


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("stride, dilation, bias", [(1, 1, False), (2, 1, True), (1, 3, False), (2, 2, True)])
def test_axis_conv_equals_the_conv3d(axis, stride, dilation, bias):
    """The 3-tap conv along x, y or z as a 2D conv on a view == the Conv3d (values and gradients)."""
    torch.manual_seed(0)
    k, s, p, d = [1, 1, 1], [1, 1, 1], [0, 0, 0], [1, 1, 1]
    k[axis], s[axis], p[axis], d[axis] = 3, stride, dilation, dilation
    conv = nn.Conv3d(5, 6, tuple(k), tuple(s), tuple(p), tuple(d), bias=bias).double()
    x = torch.randn(2, 5, 8, 6, 4, dtype=torch.float64, requires_grad=True)
    y = axis_conv(conv, x)
    ref = conv(x)
    assert y.shape == ref.shape and torch.allclose(y, ref, atol=1e-12)
    g = torch.randn_like(ref)
    ga = torch.autograd.grad((y * g).sum(), (x, conv.weight))
    gb = torch.autograd.grad((ref * g).sum(), (x, conv.weight))
    assert all(torch.allclose(a, b, atol=1e-12) for a, b in zip(ga, gb))


def test_pointwise_conv_and_avg_pool_equal_torchs():
    torch.manual_seed(0)
    x = torch.randn(2, 5, 8, 6, 4, dtype=torch.float64)
    for bias in (False, True):
        conv = nn.Conv3d(5, 7, 1, bias=bias).double()
        assert torch.allclose(pointwise_conv(conv, x), conv(x), atol=1e-12)
    for kernel in (2, (1, 2, 1), (2, 1, 1)):
        assert torch.allclose(avg_pool(x, kernel), F.avg_pool3d(x, kernel), atol=1e-12)
    other = nn.Conv3d(5, 6, 3, padding=1).double()                    # not a factorised conv: called as it is
    assert torch.equal(axis_conv(other, x), other(x))


def test_pixel_shuffle_and_subvoxel_logits_equal_a_per_voxel_loop():
    g = torch.Generator().manual_seed(0)
    B, P, K, r, (X, Y, Z) = 2, 3, 4, 2, (3, 2, 2)
    h = torch.randn(B, P, X, Y, Z, generator=g, dtype=torch.float64)
    W = torch.randn(K * r ** 3, P, 1, 1, 1, generator=g, dtype=torch.float64)
    b = torch.randn(K * r ** 3, generator=g, dtype=torch.float64)
    ref = torch.zeros(B, K, r * X, r * Y, r * Z, dtype=torch.float64)
    for n in range(B):
        for x in range(X):
            for y in range(Y):
                for z in range(Z):
                    for k in range(K):
                        for i in range(r):
                            for j in range(r):
                                for l in range(r):
                                    c = k * r ** 3 + (i * r + j) * r + l          # the documented channel order
                                    ref[n, k, r * x + i, r * y + j, r * z + l] = W[c, :, 0, 0, 0] @ h[n, :, x, y, z] + b[c]
    assert torch.allclose(subvoxel_logits(h, W, b, r), ref, atol=1e-12)
    assert torch.allclose(pixel_shuffle_3d(F.conv3d(h, W, b), r), ref, atol=1e-12)
    assert torch.allclose(subvoxel_logits(h, W, None, r), pixel_shuffle_3d(F.conv3d(h, W), r), atol=1e-12)
    with pytest.raises(ValueError, match="multiple"):
        pixel_shuffle_3d(torch.zeros(1, 12, 2, 2, 2), 2)


def test_blocked_pixel_shuffle_equals_the_permuted_one_bit_for_bit_with_its_gradient():
    """The blocked copy (pixel_shuffle_3d) against its definition (one reshape -> permute ->
    reshape): same bytes forward, same gradient as autograd of the permuted version, for
    batches above 1, r = 2 and 3, float32 and float64, and a non-contiguous input."""
    g = torch.Generator().manual_seed(3)
    cases = [((2, 3 * 8, 3, 4, 5), 2, torch.float32), ((1, 2 * 27, 2, 3, 2), 3, torch.float64),
             ((1, 20 * 8, 6, 5, 4), 2, torch.float32)]
    for shape, r, dtype in cases:
        x = torch.randn(*shape, generator=g, dtype=dtype, requires_grad=True)
        y_fast, y_ref = pixel_shuffle_3d(x, r), _shuffle_by_permute(x, r)
        assert y_fast.is_contiguous() and y_fast.shape == y_ref.shape
        assert torch.equal(y_fast, y_ref)
        go = torch.randn(y_ref.shape, generator=g, dtype=dtype)
        g_fast, = torch.autograd.grad(y_fast, x, go)
        g_ref, = torch.autograd.grad(y_ref, x, go)
        assert torch.equal(g_fast, g_ref)
        assert torch.equal(_unshuffle_by_permute(y_fast, r), x)            # the inverse undoes it
    x = torch.randn(1, 8, 4, 3, 6, generator=g).permute(0, 1, 4, 3, 2)      # (1, 8, 6, 3, 4), strided
    assert not x.is_contiguous()
    assert torch.equal(pixel_shuffle_3d(x, 2), _shuffle_by_permute(x, 2))
    h = torch.randn(1, 3, 2, 2, 2, generator=g, dtype=torch.float64, requires_grad=True)
    W = torch.randn(2 * 8, 3, 1, 1, 1, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, w: subvoxel_logits(a, w, None, 2), (h, W))


def test_subvoxel_head_starts_as_nearest_upsampling_of_an_ordinary_head():
    """ICNR init: the r^3 sub-voxels of a voxel start with the same logits, which learning then splits."""
    torch.manual_seed(0)
    head = SegmentationHead(6, 4, 5, (1, 2), up=2).eval()
    x = torch.randn(1, 6, 4, 3, 2)
    with torch.no_grad():
        y = head(x)                                                      # (1, 5, 8, 6, 4)
        coarse = y[:, :, ::2, ::2, ::2]
        up = coarse.repeat_interleave(2, 2).repeat_interleave(2, 3).repeat_interleave(2, 4)
    assert y.shape == (1, 5, 8, 6, 4) and torch.equal(y, up)


def test_segmentation_head_receptive_field_uses_dilations():
    """A voxel's logits depend on inputs up to 1 + 2 * 3 voxels away (conv0 + two 3-dilated
    convs), 1 + 3 with one conv per branch (also with the 3-dilated branch alone), 3 without conv0."""
    torch.manual_seed(0)
    for branch_convs, dilations, conv0, reach in ((2, (1, 2, 3), True, 7), (1, (1, 2, 3), True, 4),
                                                  (1, (3,), True, 4), (1, (3,), False, 3)):
        head = SegmentationHead(4, 4, 3, dilations, branch_convs=branch_convs, conv0=conv0).eval()
        assert (head.conv0 is None) == (not conv0)
        with torch.no_grad():                                        # the last ReLU open everywhere
            for m in head.modules():
                if isinstance(m, torch.nn.BatchNorm3d):
                    m.bias.fill_(10.0)
        x = torch.zeros(1, 4, 17, 17, 17, requires_grad=True)
        head(x)[0, :, 8, 8, 8].sum().backward()
        reached = (x.grad[0].abs().sum(0) > 0).nonzero()
        assert (reached - 8).abs().max() == reach


def test_receptive_field_measured_equals_the_formula_and_lite_keeps_the_latents():
    torch.manual_seed(0)                # the weights, whatever the tests before drew
    mono = receptive_field(UNet3D(channels=(8, 16, 24)))
    # MonoScene: Process(1, 2, 3) + stride-2 block at two levels: 1 + 2 (1 + 2 + 3 + 1) (1 + 2)
    assert mono["latent"] == 1 + 2 * (1 + 2 + 3 + 1) * (1 + 2) == 43
    assert mono["output"] == 59                                  # + decoder and head (notebook 02's figure)
    _, lite = _lite_unet()
    rf = receptive_field(lite)
    # lite: the stride-2 block on the lifting grid, then Process(1, 2, 3, 3) + stride-2 block: 1 + 2 + 2 (1 + 2 + 3 + 3 + 1) 2
    assert rf["latent"] == 1 + 2 * 1 + 2 * (1 + 2 + 3 + 3 + 1) * 2 == 43 == mono["latent"]
    assert rf["output"] == 51                                   # the head reaches 4 lifting voxels (MonoScene's 7)


def test_bad_arguments():
    with pytest.raises(ValueError, match="up_factor"):
        UNet3D(up_factor=4)
    with pytest.raises(ValueError, match="head_upsample"):
        UNet3D(up_factor=2, head_upsample="nearest")
    with pytest.raises(ValueError, match="branch_convs"):
        SegmentationHead(4, 4, 3, branch_convs=3)
    with pytest.raises(ValueError, match="cin .8. must equal planes .4."):
        SegmentationHead(8, 4, 3, conv0=False)


def test_full_preset_builds_and_runs_on_cpu():
    """The paper's grid: 370 x 1220 input, lifting 128 x 128 x 16, latent 32 x 32 x 4, output
    256 x 256 x 32 through the sub-voxel head (MonoScene's widths 64 / 128 / 256, head 32
    wide on the lifting grid). Every module runs at full size; the head runs on a 32 x 32 x 16
    window of its real input unless OCSOP_FULL_FORWARD=1, where the test runs
    ``model(batch)`` end to end."""
    cfg = get_config("full")
    torch.manual_seed(0)
    model = build_model(cfg, "III").eval()
    batch = fake_batch(cfg)
    with torch.no_grad():
        if os.environ.get("OCSOP_FULL_FORWARD") == "1":
            out = model(batch, stage=1)
            f3d, depth_logits, latent, logits = out["f3d"], out["depth_logits"], out["latent"], out["ssc_logits"]
            assert logits.shape == (1, 20, 256, 256, 32)
        else:
            f3d, depth_logits = model.lift(batch)
            latent, (l1, l2) = model.unet.encode(f3d)
            u = model.unet
            x = u.up_l1_full(u.up_l2_l1(u.up_l3_l2(latent) + l2) + l1)     # the head's real input
            assert x.shape == (1, 64, 128, 128, 16)
            logits = u.head(x[:, :, :32, :32])
            assert logits.shape == (1, 20, 64, 64, 32)
    assert f3d.shape == (1, 64, 128, 128, 16)
    assert latent.shape == (1, 256, 32, 32, 4)
    assert [tuple(d.shape[1:]) for d in depth_logits] == [(64, 370, 1220), (64, 185, 610), (64, 93, 305), (64, 47, 153)]
    assert torch.isfinite(logits).all() and (f3d != 0).any()
    assert model.unet.head.up == 2 and model.unet.head.conv0.out_channels == 32
