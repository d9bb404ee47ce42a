"""Encoder with dual decoders, EDD (OC-SOP Sec. III-A, Fig. 2 "main prediction branch").

The paper says: "Starting from the shared 2D encoder feature map, one decoder branch
extracts high-level semantic content, while the other estimates a dense per-pixel depth
distribution over discretized depth bins"; lifting is "performed hierarchically across
multiple decoder layers".

The paper does not give the encoder, the decoders, their widths or scales. We chose:

* **Encoder**: a compact residual CNN trained from scratch (no weights can be downloaded
  here): a stride-2 stem and one residual stage per entry of ``enc_channels`` with
  strides 2, 4, 8, 16 (MonoScene uses EfficientNet-B7 at strides up to 32; a pretrained
  backbone can be passed as ``encoder=`` and must return the list of feature maps at
  strides 2, 4, 8, 16 with the channels given in ``enc_channels``).
* **Two decoders of the same design, separate weights** (that is the "dual"): a U-Net /
  FPN top-down path from stride 16 to the finest lifting scale: at each level, upsample
  (bilinear) the coarser output, concatenate the 1x1-projected encoder skip of that stride
  (the RGB image at stride 1), then a residual 3x3 block. Width ``dec_channels`` at strides >= 4,
  halved at stride 2 and quartered at stride 1 (the fine levels hold the most pixels).
* **Heads**: at every stride in ``lift_scales`` a 1x1 conv gives D depth logits (depth
  decoder) and C content features (content decoder). All scales are lifted and summed.

Shapes: input (B, 3, H, W) normalised image; outputs lists over ``lift_scales`` of
(B, D, h_s, w_s) logits and (B, C, h_s, w_s) features, h_s = ceil(H / s) (the conv
arithmetic of stride-2 convs with padding 1). torch only.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F


def conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class ResBlock2d(nn.Module):
    """ResNet basic block: two 3x3 convs, identity or 1x1-strided shortcut."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = conv_bn_relu(cin, cout, stride)
        self.conv2 = nn.Sequential(nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout))
        self.short = (nn.Identity() if stride == 1 and cin == cout else
                      nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)))

    def forward(self, x):
        return F.relu(self.conv2(self.conv1(x)) + self.short(x))


class Encoder2d(nn.Module):
    """Compact residual encoder: features at strides 2, 4, 8, 16 (one stage per channel entry)."""

    def __init__(self, *, channels: Sequence[int] = (16, 32, 64, 96)):
        super().__init__()
        self.stem = conv_bn_relu(3, channels[0], stride=2)                                 # stride 2
        stages, cin = [], channels[0]
        for i, c in enumerate(channels):
            stages.append(ResBlock2d(cin, c, stride=1 if i == 0 else 2))                  # strides 2, 4, 8, 16
            cin = c
        self.stages = nn.ModuleList(stages)

    def forward(self, img):
        x, feats = self.stem(img), []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats                                                                       # [(B, c_i, H / 2^(i+1), W / 2^(i+1))]


class Decoder2d(nn.Module):
    """Top-down decoder from stride 16 to ``min(out_strides)``, 1x1 head at every stride in ``out_strides``."""

    def __init__(self, *, enc_channels: Sequence[int], width: int, out_channels: int, out_strides: Sequence[int]):
        super().__init__()
        self.enc_strides = [2 ** (i + 1) for i in range(len(enc_channels))]              # 2, 4, 8, 16
        self.out_strides = tuple(out_strides)
        finest, top = min(out_strides), self.enc_strides[-1]
        if finest < 1 or any(s not in (1, *self.enc_strides) for s in out_strides):
            raise ValueError(f"lift_scales must be in {(1, *self.enc_strides)}, got {tuple(out_strides)}")
        w = lambda s: max(4, width // max(1, 4 // s))                                     # noqa: E731
        self.top = nn.Conv2d(enc_channels[-1], w(top), 1)
        self.levels = [s for s in (8, 4, 2, 1) if s >= finest and s < top]                # top-down order
        lat, blk, prev = {}, {}, w(top)
        for s in self.levels:
            skip_c = 3 if s == 1 else enc_channels[self.enc_strides.index(s)]
            lat[str(s)] = nn.Conv2d(skip_c, w(s), 1)
            blk[str(s)] = ResBlock2d(prev + w(s), w(s))                                   # concat(up, skip) -> block
            prev = w(s)
        self.lateral, self.blocks = nn.ModuleDict(lat), nn.ModuleDict(blk)
        self.heads = nn.ModuleDict({str(s): nn.Conv2d(w(s), out_channels, 1) for s in self.out_strides})

    def forward(self, img, enc_feats):
        x = self.top(enc_feats[-1])                                                        # (B, w, H/16, W/16)
        outs = {}
        if str(self.enc_strides[-1]) in self.heads:
            outs[self.enc_strides[-1]] = self.heads[str(self.enc_strides[-1])](x)
        for s in self.levels:
            skip = img if s == 1 else enc_feats[self.enc_strides.index(s)]                 # (B, c, H/s, W/s)
            x = F.interpolate(x, size=skip.shape[2:], mode="bilinear", align_corners=False)
            x = self.blocks[str(s)](torch.cat([x, self.lateral[str(s)](skip)], dim=1))     # (B, w_s, H/s, W/s)
            if str(s) in self.heads:
                outs[s] = self.heads[str(s)](x)
        return [outs[s] for s in self.out_strides]


class EDD(nn.Module):
    """Shared 2D encoder + depth decoder + content decoder.

    forward(img (B, 3, H, W)) -> (depth_logits, content): two lists over ``lift_scales`` of
    (B, D, h_s, w_s) and (B, C, h_s, w_s).
    """

    def __init__(self, *, enc_channels: Sequence[int] = (16, 32, 64, 96), dec_channels: int = 32,
                 feat_channels: int = 16, depth_bins: int = 32, lift_scales: Sequence[int] = (2, 4, 8),
                 encoder: nn.Module | None = None):
        super().__init__()
        self.lift_scales = tuple(lift_scales)
        self.encoder = encoder if encoder is not None else Encoder2d(channels=enc_channels)
        kw = dict(enc_channels=enc_channels, width=dec_channels, out_strides=self.lift_scales)
        self.depth_decoder = Decoder2d(out_channels=depth_bins, **kw)
        self.content_decoder = Decoder2d(out_channels=feat_channels, **kw)

    def forward(self, img):
        enc = self.encoder(img)                                                            # shared features
        return self.depth_decoder(img, enc), self.content_decoder(img, enc)
