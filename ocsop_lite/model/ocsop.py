"""The OC-SOP model: wires EDD, soft lifting, the 3D U-Net and the object branch (detector,
NMS, box fusion) from the config (OC-SOP Fig. 2, Sec. III; ablation settings of Table II).
This is the one place the model is built: training, inference and the benchmark all call
``build_model``.

    model = build_model(cfg, setting="III")      # main prediction branch only
    out = model(batch, stage=1)                  # dict, see docs/interfaces.md

Settings (Table II): I full model, II concat fusion instead of deformable attention,
III no detection branch, IV no dual decoder: the U-Net is fed a pseudo-LiDAR occupancy
volume built from an external depth map (``batch["ext_depth"]`` (B, H, W) when the batch
has it, else the rendered ``batch["depth"]`` with seeded noise, see
``lifting.noisy_depth``), through a small 3D stem (two 3x3x3 conv + BN + ReLU) to the
U-Net's input width. I and II add the object branch: ``BEVDetector`` on F3D
(Sec. III-B), then at stage 3 the decoded boxes pass the paper's objectness threshold
(0.2) and rotated NMS (IoU 0.7), at most ``det.max_boxes`` per sample, and are fused into
the U-Net latent by ``BoxFusion`` (I, deformable cross-attention, Sec. III-C) or
``ConcatBoxFusion`` (II).

Forward (``stage``): 1 = backbone + U-Net, 2 = backbone + detection head (no U-Net),
3 = everything. The trainer freezes; the model only decides what runs.

Seed rule (we chose, for a controlled Table II): ``build_model(cfg, setting, seed=S)``
builds each top-level module (edd, pl_stem, unet, detector, fusion) under its own
generator, seeded from (S, module name) by ``module_seed``, so a module starts from the
same weights whatever the setting and whatever else is built: I, II and III share their
EDD and U-Net at initialisation, IV its U-Net, I and II their detector (and the parts of
the two fusions that have the same shape: the box MLP and the fusion convolutions). The
global torch RNG is neither read nor advanced. ``seed`` defaults to ``cfg.train.seed``.

Fusion modes (``model.fusion_mode``, or ``forward(..., fusion_mode=)``), settings I and II:
``"pred"`` (default) fuses the kept predicted boxes; ``"off"`` runs everything (detector,
NMS, U-Net) but skips the fusion, the latent going to the decoder as it is (the diagnostic
"I (no fusion)"); ``"gt"`` fuses the batch's ground-truth boxes instead (class one-hot,
objectness 1), an upper bound of what better boxes would give. While training stage 3 in
mode "pred", each ground-truth box also joins the fused set with probability
``gt_mix_prob``, jittered (``gt_jitter``, see ``FusionConfig``; our choice: the fusion
learns to use boxes before the detector's are good, and to tolerate their errors).

Lifting depth (``lift_depth``, settings I-III; a diagnostic we added, not in the paper): "edd"
(default, the paper) lifts along the EDD's depth distribution; "estimate" lifts along an
external depth estimate instead (``batch["ext_depth"]``, else setting IV's error model on the
rendered depth), as a histogram: at each lifting scale, the share of the cell's pixels whose
estimate falls in each depth bin (``estimate_depth_probs``). The EDD still supplies the content
features and its depth head still learns from the depth loss. It measures what better depth
would give the whole chain (docs/chain.md).

Bad input (wrong image or projection shape, NaN, missing keys) raises ``ValueError``
naming the tensor and the expected shape, before any computation.
"""
from __future__ import annotations

import zlib

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import LIFT_DEPTHS, Config
from ..config import setting as setting_spec
from .detector import BEVDetector
from .edd import EDD
from .fusion import BoxFusion, ConcatBoxFusion
from .lifting import depth_to_bin_index, lift_features, noisy_depth, pseudo_lidar_occupancy
from .nms import batched_select
from .unet3d import UNet3D

FUSION_MODES = ("pred", "off", "gt")
MODULE_ORDER = ("edd", "pl_stem", "unet", "detector", "fusion")   # built in this order, each under its own seed


def module_seed(seed: int, name: str) -> int:
    """Seed of one top-level module: crc32 of "name/seed" (stable across runs and platforms)."""
    return zlib.crc32(f"ocsop-lite/{name}/{int(seed)}".encode())


def _seeded(seed: int, name: str, make):
    """Build ``make()`` under a CPU generator seeded from (seed, name); the global RNG is restored."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(module_seed(seed, name))
        return make()


def frame_seed(meta: dict | None, b: int) -> int:
    """Seed of a frame's pseudo-LiDAR noise: crc32 of "sequence/frame" (index b without meta)."""
    if not meta:
        return b
    return zlib.crc32(f"{meta.get('sequence', '')}/{meta.get('frame', b)}".encode())


class PseudoLidarStem(nn.Sequential):
    """Setting IV: occupancy (B, 1, X', Y', Z') -> (B, c0, X', Y', Z')."""

    def __init__(self, c0: int):
        super().__init__(nn.Conv3d(1, c0, 3, padding=1, bias=False), nn.BatchNorm3d(c0), nn.ReLU(inplace=True),
                         nn.Conv3d(c0, c0, 3, padding=1, bias=False), nn.BatchNorm3d(c0), nn.ReLU(inplace=True))


class OCSOP(nn.Module):
    """Main branch (EDD + lifting or pseudo-LiDAR stem) + U-Net, with slots for the object branch.

    Keyword arguments: ``edd`` (None = setting IV, then ``pl_stem`` is required), ``unet``,
    ``detector`` / ``fusion`` (None = no object branch), and the geometry the lifting needs
    (``lift_dims``, ``lift_voxel_size``, ``origin``, ``crop_wh``, ``input_hw``, depth bins);
    ``pl_noise``: keyword arguments of ``lifting.noisy_depth`` (setting IV);
    ``gt_mix_prob`` / ``gt_jitter``: stage-3 training boxes (module docstring).
    """

    def __init__(self, *, unet: UNet3D, edd: EDD | None = None, pl_stem: nn.Module | None = None,
                 detector: nn.Module | None = None, fusion: nn.Module | None = None,
                 lift_dims=(64, 64, 8), lift_voxel_size: float = 0.8, origin=(0.0, -25.6, -2.0),
                 crop_wh=(1220, 370), input_hw=(92, 305), d_min: float = 2.0,
                 d_max: float = 60.0, depth_spacing: str = "lid", pl_noise: dict | None = None, setting: str = "III",
                 obj_threshold: float = 0.2, nms_iou: float = 0.7, max_boxes: int = 20, gt_mix_prob: float = 0.0,
                 gt_jitter=(0.0, 0.0, 0.0, 0.0), num_det_classes: int = 3, fusion_level: int = 3,
                 lift_depth: str = "edd"):
        super().__init__()
        if (edd is None) == (pl_stem is None):
            raise ValueError("give exactly one of edd (settings I-III) and pl_stem (setting IV)")
        if lift_depth not in LIFT_DEPTHS:
            raise ValueError(f"lift_depth must be one of {LIFT_DEPTHS}, got {lift_depth!r}")
        self.lift_depth = lift_depth
        self.edd, self.pl_stem, self.unet, self.detector, self.fusion = edd, pl_stem, unet, detector, fusion
        self.lift_dims = tuple(lift_dims)
        self.lift_voxel_size, self.origin = lift_voxel_size, tuple(origin)
        self.crop_wh, self.input_hw = tuple(crop_wh), tuple(input_hw)
        self.d_min, self.d_max, self.depth_spacing = d_min, d_max, depth_spacing
        # setting IV's external-depth error model: keyword arguments of lifting.noisy_depth
        self.pl_noise = dict(sigma=0.0) if pl_noise is None else dict(pl_noise)
        self.setting = setting
        self.obj_threshold, self.nms_iou, self.max_boxes = obj_threshold, nms_iou, max_boxes
        self.gt_mix_prob, self.gt_jitter = float(gt_mix_prob), tuple(float(v) for v in gt_jitter)
        self.num_det_classes = int(num_det_classes)
        self.fusion_mode = "pred"
        self.fusion_level = int(fusion_level)      # the U-Net level the fusion writes into (unet3d.LEVELS)

    # ------------------------------------------------------------------ input checks
    def check_batch(self, batch: dict) -> int:
        """Raise ValueError naming the tensor if the batch does not fit this model; return B."""
        H, W = self.input_hw
        N = self.lift_dims[0] * self.lift_dims[1] * self.lift_dims[2]

        def get(key):
            if key not in batch:
                raise ValueError(f"batch[{key!r}] is missing (see docs/interfaces.md)")
            return batch[key]

        img = get("img")
        if not torch.is_tensor(img) or img.dim() != 4 or img.shape[1] != 3 or tuple(img.shape[2:]) != (H, W):
            raise ValueError(f"batch['img']: expected (B, 3, {H}, {W}) for this preset, got {tuple(getattr(img, 'shape', ()))}")
        B = img.shape[0]
        expected = {"proj_uv": (B, N, 2), "proj_depth": (B, N), "fov_mask": (B, N)}
        if self.pl_stem is not None:
            expected = {"K": (B, 3, 3), "T_velo_2_cam": (B, 4, 4)}
        if self.pl_stem is not None or self.lift_depth == "estimate":
            expected["ext_depth" if "ext_depth" in batch else "depth"] = (B, H, W)
        for key, shape in expected.items():
            t = get(key)
            if not torch.is_tensor(t) or tuple(t.shape) != shape:
                raise ValueError(f"batch[{key!r}]: expected shape {shape} (lifting grid {self.lift_dims}, "
                                 f"input {H}x{W}), got {tuple(getattr(t, 'shape', ()))}")
        if self.edd is not None and batch["fov_mask"].dtype != torch.bool:
            raise ValueError(f"batch['fov_mask']: expected dtype torch.bool, got {batch['fov_mask'].dtype}")
        for key in ("img", *expected):
            t = batch[key]
            if t.is_floating_point() and not torch.isfinite(t).all():
                raise ValueError(f"batch[{key!r}] contains NaN or inf")
        return B

    # ------------------------------------------------------------------ forward
    def lift(self, batch: dict) -> tuple[torch.Tensor, list | None]:
        """Image -> F3D (B, c0, X', Y', Z') and the depth logits (None in setting IV)."""
        if self.edd is None:
            occ = pseudo_lidar_occupancy(self.external_depth(batch), K=batch["K"], T_velo_2_cam=batch["T_velo_2_cam"],
                                         dims=self.lift_dims, voxel_size=self.lift_voxel_size, origin=self.origin,
                                         img_w=self.crop_wh[0], img_h=self.crop_wh[1])        # (B, 1, X', Y', Z')
            return self.pl_stem(occ.to(batch["img"].dtype)), None
        depth_logits, content = self.edd(batch["img"])                                         # lists over scales
        if self.lift_depth == "estimate":
            probs = self.estimate_depth_probs(self.external_depth(batch), [c.shape[-2:] for c in content],
                                              num_bins=depth_logits[0].shape[1])              # (B, D, h_s, w_s)
            return self.lift_along(batch, [p.to(c.dtype) for p, c in zip(probs, content)], content), depth_logits
        return self.soft_lift(batch, depth_logits, content), depth_logits

    def external_depth(self, batch: dict) -> torch.Tensor:
        """(B, H, W) metres: ``batch["ext_depth"]`` if given (a user's depth maps, untouched), else
        the rendered ``batch["depth"]`` through setting IV's error model (``noisy_depth``, seeded
        per frame)."""
        depth = batch.get("ext_depth")
        if depth is None:
            seeds = [frame_seed(m, b) for b, m in enumerate(batch.get("meta") or [None] * batch["depth"].shape[0])]
            depth = noisy_depth(batch["depth"], seeds=seeds, **self.pl_noise)                  # (B, H, W)
        return depth

    def estimate_depth_probs(self, depth: torch.Tensor, sizes, *, num_bins: int) -> list:
        """A depth map (B, H, W) -> per size (h, w): (B, D, h, w), the share of the cell's pixels
        whose depth falls in each bin (adaptive average pooling of the one-hot bins; a pixel
        without depth or outside [d_min, d_max) counts in no bin, so a cell sums to its share of
        such pixels, 0 in the sky)."""
        idx = depth_to_bin_index(depth, d_min=self.d_min, d_max=self.d_max, num_bins=num_bins,
                                 spacing=self.depth_spacing, invalid=num_bins)               # (B, H, W), D = none
        onehot = F.one_hot(idx, num_bins + 1)[..., :num_bins].permute(0, 3, 1, 2).float()    # (B, D, H, W)
        return [F.adaptive_avg_pool2d(onehot, tuple(int(v) for v in hw)) for hw in sizes]    # (B, D, h, w)

    def soft_lift(self, batch: dict, depth_logits: list, content: list) -> torch.Tensor:
        """EDD's outputs -> F3D (B, C, X', Y', Z'): depth softmax, then the soft lifting along
        the batch's projection (the second half of ``lift``; the benchmark times it alone)."""
        probs = [lg.softmax(dim=1) for lg in depth_logits]                                     # (B, D, h_s, w_s)
        return self.lift_along(batch, probs, content)

    def lift_along(self, batch: dict, probs: list, content: list) -> torch.Tensor:
        """Content features lifted along depth distributions ``probs`` (per scale (B, D, h_s, w_s))."""
        return lift_features(content, probs, proj_uv=batch["proj_uv"], proj_depth=batch["proj_depth"],
                             fov_mask=batch["fov_mask"], dims=self.lift_dims, img_w=self.crop_wh[0],
                             img_h=self.crop_wh[1], d_min=self.d_min, d_max=self.d_max,
                             spacing=self.depth_spacing)                                       # (B, C, X', Y', Z')

    def forward(self, batch: dict, stage: int = 3, *, fusion_mode: str | None = None) -> dict:
        if stage not in (1, 2, 3):
            raise ValueError(f"stage must be 1, 2 or 3, got {stage}")
        mode = self.fusion_mode if fusion_mode is None else fusion_mode
        if mode not in FUSION_MODES:
            raise ValueError(f"fusion_mode must be one of {FUSION_MODES}, got {mode!r}")
        self.check_batch(batch)
        f3d, depth_logits = self.lift(batch)
        out = {"f3d": f3d}
        if depth_logits is not None:
            out["depth_logits"] = depth_logits
        if self.detector is not None and stage in (2, 3):
            # object branch on F3D (Sec. III-B); while training stage 2 the ground-truth centre
            # cells join the top-K candidates so the MLPs see positives from the first step
            gt = batch.get("boxes") if (self.training and stage == 2) else None
            out["det"] = self.detector(f3d, gt_boxes=gt)
        if stage == 2:
            return out
        latent, skips = self.unet.encode(f3d)                 # (B, c2, X'/4, Y'/4, Z'/4)
        out["latent"] = latent
        if self.fusion is not None and stage == 3 and "det" in out:
            boxes, scores, labels, vectors = self.select_boxes(out["det"])
            out.update(boxes=boxes, scores=scores, labels=labels)
            if mode == "gt":
                fboxes, fvectors = self.gt_box_vectors(batch)
            elif self.training and self.gt_mix_prob > 0 and "boxes" in batch:
                fboxes, fvectors = self.mix_gt_boxes(batch, boxes, vectors)
            else:
                fboxes, fvectors = boxes, vectors
            level = self.fusion_level                         # U-Net level fused into (1, 2, 3 = latent)
            feat = out["fusion_in"] = self.unet.feature(latent, skips, level)
            if mode != "off":
                feat = self.fusion(feat, fboxes, fvectors)        # box tokens -> that level (Sec. III-C)
                latent, skips = self.unet.with_feature(latent, skips, level, feat)
                out["fused_boxes"] = fboxes
            out["fusion_out"], out["latent_fused"] = feat, latent
        out["ssc_logits"] = self.unet.decode(latent, skips)   # (B, 20, X, Y, Z)
        return out

    def gt_box_vectors(self, batch: dict, boxes=None, labels=None, objectness=None):
        """Ground-truth boxes as the fusion's input: lists of B (n, 7) boxes and (n, 8 + C + 1)
        vectors b = [p, s, sin, cos, one-hot class, o] (o = 1 unless ``objectness`` gives B (n,))."""
        if boxes is None:
            if "boxes" not in batch or "box_labels" not in batch:
                raise ValueError("fusion_mode 'gt' needs batch['boxes'] and batch['box_labels'] (a data set with label_2)")
            boxes, labels = batch["boxes"], batch["box_labels"]
        dev = batch["img"].device
        vecs, out_boxes = [], []
        for b, (bx, lb) in enumerate(zip(boxes, labels)):
            bx = bx.to(dev, torch.float32).reshape(-1, 7)                                # (n, 7)
            onehot = torch.nn.functional.one_hot(lb.to(dev).long(), self.num_det_classes).float()  # (n, C)
            o = (torch.ones(bx.shape[0], device=dev) if objectness is None else objectness[b].to(dev))[:, None]
            yaw = bx[:, 6:7]
            vecs.append(torch.cat([bx[:, :6], torch.sin(yaw), torch.cos(yaw), onehot, o], dim=1))  # (n, 8 + C + 1)
            out_boxes.append(bx)
        return out_boxes, vecs

    def mix_gt_boxes(self, batch: dict, boxes: list, vectors: list):
        """Stage-3 training: predicted boxes + each GT box with probability gt_mix_prob, jittered
        (centre x/y, centre z: Gaussian metres; size: one log-normal factor per box,
        exp(s * mean of three standard normals), log-size std s / sqrt(3); yaw: Gaussian radians)
        with an objectness uniform in (obj_threshold, 1). Draws from the global torch RNG (CPU)."""
        sxy, sz, ssize, syaw = self.gt_jitter
        gb, gl, go = [], [], []
        for bx, lb in zip(batch["boxes"], batch["box_labels"]):
            bx = bx.detach().float().cpu().reshape(-1, 7)                                # (n, 7)
            keep = torch.rand(bx.shape[0]) < self.gt_mix_prob
            bx, lb = bx[keep], lb.cpu()[keep]
            n = bx.shape[0]
            noise = torch.randn(n, 6)
            bx = torch.cat([bx[:, :2] + sxy * noise[:, :2], bx[:, 2:3] + sz * noise[:, 2:3],
                            bx[:, 3:6] * torch.exp(ssize * noise[:, 3:6].mean(1, keepdim=True)),
                            bx[:, 6:7] + syaw * torch.randn(n, 1)], dim=1)              # one scale per box
            gb.append(bx)
            gl.append(lb)
            go.append(self.obj_threshold + (1 - self.obj_threshold) * torch.rand(n))
        gboxes, gvecs = self.gt_box_vectors(batch, gb, gl, go)
        mixed_b = [torch.cat([p, g.to(p)], 0) for p, g in zip(boxes, gboxes)]
        mixed_v = [torch.cat([p, g.to(p)], 0) for p, g in zip(vectors, gvecs)]
        return mixed_b, mixed_v

    def select_boxes(self, det: dict):
        """Decode the candidates, keep objectness > threshold, rotated NMS, at most max_boxes.

        Returns four lists of B tensors: boxes (n_b, 7) LiDAR metres/radians, scores (n_b,),
        labels (n_b,) detection-class index, vectors (n_b, 8 + C + 1) the paper's box vector b.
        """
        dec = self.detector.decode(det)                       # (B, K, ...) batched, no gradient
        boxes, scores, keep = batched_select(list(dec["boxes"]), list(dec["scores"]), self.obj_threshold,
                                             self.nms_iou, self.max_boxes)
        labels = [dec["labels"][b][k] for b, k in enumerate(keep)]
        vectors = [dec["vectors"][b][k] for b, k in enumerate(keep)]
        return boxes, scores, labels, vectors


def build_detector(cfg: Config, setting: str) -> nn.Module:
    """The BEV detection head of setting I or II from the config."""
    spec = setting_spec(setting)
    if not spec.detection:
        raise ValueError(f"setting {setting} has no detection branch")
    g, d = cfg.grid, cfg.det
    return BEVDetector(in_channels=cfg.edd.feat_channels if spec.dual_decoder else cfg.unet.channels[0],
                       num_classes=len(d.classes), bev_channels=d.bev_channels, bev_layers=d.bev_layers,
                       mlp_hidden=d.mlp_hidden, top_k=d.top_k, grid_origin=g.origin, cell_size=g.lift_voxel_size,
                       z_range=(g.origin[2], g.origin[2] + g.lift_dims[2] * g.lift_voxel_size),
                       bev_pool=d.bev_pool, heights=g.lift_dims[2])


def build_fusion(cfg: Config, setting: str) -> nn.Module:
    """The box fusion of setting I (deformable attention) or II (concatenation) from the config."""
    spec = setting_spec(setting)
    if not spec.detection:
        raise ValueError(f"setting {setting} has no detection branch")
    g, d, f = cfg.grid, cfg.det, cfg.fusion
    box_dim = 8 + len(d.classes) + 1                          # b = [p (3), s (3), sin, cos, c (C), o]
    common = dict(latent_channels=cfg.unet.channels[f.level - 1], box_dim=box_dim, dim=f.dim, grid_origin=g.origin,
                  latent_voxel_size=g.level_voxel_size(f.level), footprint_margin=f.footprint_margin)  # the fused level
    if spec.fusion == "deformable":
        return BoxFusion(heads=f.heads, points=f.points, offset_scale=f.offset_scale, **common)
    return ConcatBoxFusion(**common)


def build_object_branch(cfg: Config, setting: str) -> tuple[nn.Module, nn.Module]:
    """(detector, fusion) of setting I (deformable) or II (concatenation) from the config
    (unseeded: they draw from the global RNG; ``build_model`` seeds each)."""
    return build_detector(cfg, setting), build_fusion(cfg, setting)


def build_model(cfg: Config, setting: str = "III", seed: int | None = None, *, detector: nn.Module | None = None,
                fusion: nn.Module | None = None, encoder: nn.Module | None = None) -> OCSOP:
    """The model of one ablation setting (Table II) from the config; ``lite`` and ``full``
    build the same modules with different numbers. ``encoder``: optional pretrained 2D
    backbone (strides 2, 4, 8, 16, channels cfg.edd.enc_channels), never a default.

    ``seed`` (default ``cfg.train.seed``): the seed rule of the module docstring; modules
    passed in (``detector``, ``fusion``, ``encoder``) keep their own weights."""
    spec = setting_spec(setting)                              # ValueError naming SETTINGS otherwise
    seed = cfg.train.seed if seed is None else int(seed)
    if spec.detection and (detector is None) != (fusion is None):
        raise ValueError(f"setting {setting}: pass both detector= and fusion=, or neither (built from cfg)")
    if not spec.detection and (detector is not None or fusion is not None):
        raise ValueError(f"setting {setting} has no detection branch; do not pass detector/fusion")
    e, u, g = cfg.edd, cfg.unet, cfg.grid
    if spec.dual_decoder and e.feat_channels != u.channels[0]:
        raise ValueError(f"edd.feat_channels={e.feat_channels} must equal unet.channels[0]={u.channels[0]} (F3D width)")
    up_factor = g.dims[0] // g.lift_dims[0]
    makers = {
        "edd": (lambda: EDD(enc_channels=e.enc_channels, dec_channels=e.dec_channels, feat_channels=e.feat_channels,
                            depth_bins=e.depth_bins, lift_scales=e.lift_scales, encoder=encoder))
        if spec.dual_decoder else None,
        "pl_stem": None if spec.dual_decoder else (lambda: PseudoLidarStem(u.channels[0])),
        "unet": lambda: UNet3D(channels=u.channels, num_classes=20, up_factor=up_factor, head_channels=u.head_channels,
                               head_dilations=u.head_dilations, head_branch_convs=u.head_branch_convs,
                               head_upsample=u.head_upsample, process_dilations=u.process_dilations,
                               reduction=u.reduction, inner_min=u.inner_min, head_conv0=u.head_conv0),
        "detector": (lambda: build_detector(cfg, setting)) if spec.detection and detector is None else None,
        "fusion": (lambda: build_fusion(cfg, setting)) if spec.detection and fusion is None else None,
    }
    built = {"detector": detector, "fusion": fusion}
    for name in MODULE_ORDER:                                 # fixed order; each module under its own seed
        if makers[name] is not None:
            built[name] = _seeded(seed, name, makers[name])
    pl = dict(sigma=u.pl_noise, sigma_per_m=u.pl_noise_per_m, corr=u.pl_corr, frame_share=u.pl_frame_share,
              blur=u.pl_blur)
    return OCSOP(unet=built["unet"], edd=built.get("edd"), pl_stem=built.get("pl_stem"), detector=built["detector"],
                 fusion=built["fusion"], lift_dims=g.lift_dims, lift_voxel_size=g.lift_voxel_size, origin=g.origin,
                 crop_wh=(cfg.image.crop_w, cfg.image.crop_h), input_hw=cfg.image.input_hw, d_min=e.depth_min,
                 d_max=e.depth_max, depth_spacing=e.depth_spacing, pl_noise=pl, setting=setting,
                 obj_threshold=cfg.det.obj_threshold, nms_iou=cfg.det.nms_iou, max_boxes=cfg.det.max_boxes,
                 gt_mix_prob=cfg.fusion.gt_mix_prob, gt_jitter=cfg.fusion.gt_jitter,
                 num_det_classes=len(cfg.det.classes), fusion_level=cfg.fusion.level,
                 lift_depth=e.lift_depth if spec.dual_decoder else "edd")
