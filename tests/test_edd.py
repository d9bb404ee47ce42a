"""EDD: shapes at both presets, gradients reach the shared encoder through both decoders,
the decoders are separate, an optional encoder replaces the default."""
import pytest
import torch
import torch.nn as nn

from ocsop_lite.config import get_config
from ocsop_lite.model.edd import EDD, Encoder2d


def _edd(cfg, **kw):
    e = cfg.edd
    return EDD(enc_channels=e.enc_channels, dec_channels=e.dec_channels, feat_channels=e.feat_channels,
               depth_bins=e.depth_bins, lift_scales=e.lift_scales, **kw)


@pytest.mark.parametrize("preset", ["lite"])     # full: tests/test_unet3d.py::test_full_preset_builds_and_runs_on_cpu
def test_shapes(preset):
    torch.manual_seed(0)
    cfg = get_config(preset)
    H, W = cfg.image.input_hw
    edd = _edd(cfg).eval()
    with torch.no_grad():
        depth, content = edd(torch.randn(1, 3, H, W))
    assert len(depth) == len(content) == len(cfg.edd.lift_scales)
    for s, d, c in zip(cfg.edd.lift_scales, depth, content):
        hs, ws = -(-H // s), -(-W // s)                                  # ceil, stride-2 convs with padding 1
        assert d.shape == (1, cfg.edd.depth_bins, hs, ws)
        assert c.shape == (1, cfg.edd.feat_channels, hs, ws)


def test_gradients_reach_encoder_through_both_decoders():
    torch.manual_seed(0)
    cfg = get_config("lite")
    edd = _edd(cfg)
    img = torch.randn(1, 3, *cfg.image.input_hw)

    def grads(pick):
        edd.zero_grad()
        depth, content = edd(img)
        sum(t.square().mean() for t in pick(depth, content)).backward()
        enc = [p.grad for p in edd.encoder.parameters()]
        dd = [p.grad for p in edd.depth_decoder.parameters()]
        cd = [p.grad for p in edd.content_decoder.parameters()]
        norm = lambda gs: sum(0.0 if g is None else g.abs().sum().item() for g in gs)   # noqa: E731
        return norm(enc), norm(dd), norm(cd)

    enc, dd, cd = grads(lambda d, c: d)                                  # depth decoder only
    assert enc > 0 and dd > 0 and cd == 0
    enc, dd, cd = grads(lambda d, c: c)                                  # content decoder only
    assert enc > 0 and dd == 0 and cd > 0
    # the stem's gradient is nonzero in both cases (the encoder is shared end to end)
    for pick in (lambda d, c: d, lambda d, c: c):
        edd.zero_grad()
        sum(t.mean() for t in pick(*edd(img))).backward()
        assert edd.encoder.stem[0].weight.grad.abs().sum() > 0


def test_optional_encoder_is_used():
    cfg = get_config("lite")
    calls = []

    class Wrapped(nn.Module):
        def __init__(self):
            super().__init__()
            self.inner = Encoder2d(channels=cfg.edd.enc_channels)

        def forward(self, x):
            calls.append(x.shape)
            return self.inner(x)

    edd = _edd(cfg, encoder=Wrapped())
    edd(torch.randn(1, 3, *cfg.image.input_hw))
    assert calls == [(1, 3, *cfg.image.input_hw)]


def test_bad_lift_scale():
    with pytest.raises(ValueError, match="lift_scales"):
        EDD(lift_scales=(3,))
