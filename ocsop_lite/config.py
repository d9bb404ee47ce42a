"""Configuration: frozen dataclasses and the two named presets.

Every number a module needs comes from here. Presets differ only in numbers:
no module is special-cased for ``lite``.

    cfg = get_config("lite")                       # CPU, seconds per step
    cfg = get_config("full")                       # the paper's 256 x 256 x 32 grid
    cfg = get_config("lite", scale=2)              # grid divisor between the two
    cfg = override(cfg, "train.lr", 3e-4)          # one field, dotted path

Conventions (SemanticKITTI / MonoScene): LiDAR frame, x forward, y left, z up, metres.
The scene volume is 51.2 m x 51.2 m x 6.4 m with origin (0, -25.6, -2.0); at scale s the
output grid is (256/s, 256/s, 32/s) voxels of 0.2*s m, index order (X, Y, Z).

The paper says: 256x256x32 grid of 0.2 m voxels, 20 classes, objectness threshold 0.2,
NMS IoU 0.7, three stages of 5 / 10 / 10 epochs.
We chose (the paper is silent): every other number below; each field says why where
the reason is not obvious, and docs/choices.md collects them.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

# --------------------------------------------------------------------------- scene
FULL_DIMS = (256, 256, 32)          # SemanticKITTI SSC grid (X, Y, Z)
FULL_VOXEL_SIZE = 0.2               # metres
VOXEL_ORIGIN = (0.0, -25.6, -2.0)   # metres, LiDAR frame, corner of voxel (0, 0, 0)
SCENE_SIZE = (51.2, 51.2, 6.4)      # metres
CROP_W, CROP_H = 1220, 370          # MonoScene's top-left crop of KITTI cam-2 images
NUM_CLASSES = 20                    # learning ids 0..19 (0 = empty), 255 = ignored
IGNORE_INDEX = 255


# --------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class Setting:
    """One row of the paper's Table II: which parts of the model a setting has.

    The paper says: I = the full model; II = concatenation instead of deformable attention
    for the fusion; III = no detection branch; IV = no dual decoder (depth from an external
    estimate, lifted as pseudo-LiDAR). Every other module reads these flags; nothing else
    decides what a setting contains.
    """
    name: str
    detection: bool                  # object branch: BEV detector + box fusion (stages 2 and 3 exist)
    fusion: str | None               # "deformable" (I) | "concat" (II) | None
    dual_decoder: bool               # EDD + soft lifting; False: pseudo-LiDAR stem from an external depth (IV)
    title: str


SETTING_TABLE = {
    "I": Setting("I", detection=True, fusion="deformable", dual_decoder=True, title="full model"),
    "II": Setting("II", detection=True, fusion="concat", dual_decoder=True, title="concat fusion"),
    "III": Setting("III", detection=False, fusion=None, dual_decoder=True, title="no detection branch"),
    "IV": Setting("IV", detection=False, fusion=None, dual_decoder=False, title="no dual decoder (pseudo-LiDAR)"),
}
SETTINGS = tuple(SETTING_TABLE)      # ("I", "II", "III", "IV")


def setting(name: str) -> Setting:
    """The ``Setting`` of a Table II name; ValueError naming the valid ones otherwise."""
    if name not in SETTING_TABLE:
        raise ValueError(f"setting must be one of {SETTINGS}, got {name!r}")
    return SETTING_TABLE[name]


LIFT_DEPTHS = ("edd", "estimate")   # EDDConfig.lift_depth
BEV_POOLS = ("mean", "heights")     # DetectorConfig.bev_pool (model.detector.BEV_POOLS)


@dataclass(frozen=True)
class GridConfig:
    scale: int = 4                   # output-grid divisor of the 256x256x32 grid: 1, 2 or 4
    lift_divisor: int = 1            # lifting grid = output grid / lift_divisor (MonoScene KITTI: 2)

    @property
    def dims(self) -> tuple[int, int, int]:
        """Output grid (X, Y, Z) of this preset."""
        return tuple(d // self.scale for d in FULL_DIMS)  # type: ignore[return-value]

    @property
    def voxel_size(self) -> float:
        return FULL_VOXEL_SIZE * self.scale

    @property
    def lift_dims(self) -> tuple[int, int, int]:
        """Lifting grid (X', Y', Z') where 2D features become the 3D volume F3D."""
        return tuple(d // self.lift_divisor for d in self.dims)  # type: ignore[return-value]

    @property
    def lift_voxel_size(self) -> float:
        return self.voxel_size * self.lift_divisor

    @property
    def latent_dims(self) -> tuple[int, int, int]:
        """U-Net latent: two 2x downsamplings of the lifting grid."""
        return tuple(d // 4 for d in self.lift_dims)  # type: ignore[return-value]

    @property
    def latent_voxel_size(self) -> float:
        """Edge of one latent voxel in metres (lifting voxel x 4)."""
        return self.lift_voxel_size * 4

    def level_dims(self, level: int) -> tuple[int, int, int]:
        """U-Net level 1 (lifting grid), 2 (one downsampling) or 3 (the latent): its grid."""
        if level not in (1, 2, 3):
            raise ValueError(f"U-Net level must be 1, 2 or 3, got {level!r}")
        return tuple(d // 2 ** (level - 1) for d in self.lift_dims)  # type: ignore[return-value]

    def level_voxel_size(self, level: int) -> float:
        """Edge of one voxel of U-Net level 1, 2 or 3 in metres (the fusion samples its level)."""
        self.level_dims(level)
        return self.lift_voxel_size * 2 ** (level - 1)

    @property
    def origin(self) -> tuple[float, float, float]:
        return VOXEL_ORIGIN


@dataclass(frozen=True)
class ImageConfig:
    crop_w: int = CROP_W             # top-left crop of the raw image (pixels)
    crop_h: int = CROP_H
    resize: float = 0.25             # network input = crop * resize (lite: 305 x 92)
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)   # ImageNet statistics, as MonoScene
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    @property
    def input_hw(self) -> tuple[int, int]:
        """(H, W) of the network input."""
        return (int(round(self.crop_h * self.resize)), int(round(self.crop_w * self.resize)))


@dataclass(frozen=True)
class EDDConfig:
    """Encoder with dual decoders (paper Sec. III-A)."""
    enc_channels: tuple[int, ...] = (16, 32, 64, 96)   # residual stages, strides 2, 4, 8, 16
    dec_channels: int = 32           # width of both decoders
    feat_channels: int = 16          # C: content feature channels lifted to 3D
    lift_scales: tuple[int, ...] = (2, 4, 8)   # decoder output strides used for lifting (summed)
    depth_bins: int = 32             # D
    depth_min: float = 2.0           # metres (camera z); few in-view voxel centres lie nearer (the nearest ~0.9 m)
    depth_max: float = 60.0          # metres; the farthest in-view voxel is ~50.5 m ahead, so the last bins stay unread
    depth_spacing: str = "lid"       # "uniform" | "lid" (CaDDN) | "sid" (spacing-increasing)
    # which depth distribution the soft lifting reads (settings I-III): "edd" = the EDD's own
    # (the paper); "estimate" = a diagnostic of ours: the share of each feature cell's pixels
    # whose external depth estimate (batch["ext_depth"], else setting IV's error model on the
    # rendered depth, unet.pl_*) falls in each bin. The EDD still gives the content features
    # and still learns its depth head; only what the lifting reads changes (docs/chain.md)
    lift_depth: str = "edd"


@dataclass(frozen=True)
class UNetConfig:
    """MonoScene-style 3D completion U-Net (paper Sec. III-A)."""
    channels: tuple[int, int, int] = (16, 32, 48)   # lifting grid, 1/2, 1/4 (= latent)
    head_dilations: tuple[int, ...] = (1, 2, 3)     # MonoScene's ASPP-like completion head
    head_channels: int = 0           # completion-head width; 0 = channels[0] // 2 (MonoScene's rule)
    head_branch_convs: int = 2       # dilated convs per head branch (MonoScene 2; 1 = plain ASPP)
    head_conv0: bool = True          # MonoScene's 3x3x3 conv before the branches (False: the branches read the U-Net's features)
    # output grid finer than the lifting grid: "shuffle" = sub-voxel head on the lifting grid
    # (1x1x1 conv to 20 r^3 channels + 3D pixel shuffle), "transpose" = MonoScene's extra
    # ConvTranspose3d and the whole head on the output grid
    head_upsample: str = "transpose"
    process_dilations: tuple[tuple[int, ...], tuple[int, ...]] = ((1, 2, 3), (1, 2, 3))  # Bottleneck3D blocks per level (MonoScene)
    reduction: int = 4               # Bottleneck3D inner width = max(inner_min, cout // reduction) (MonoScene 4)
    inner_min: int = 4
    # setting IV's synthetic "external" depth: a monocular-network-like error model
    # (lifting.noisy_depth): log-depth error of std pl_noise + pl_noise_per_m * depth, spatially
    # correlated over pl_corr x image width, a share pl_frame_share of its variance per frame, and
    # object boundaries blurred (inverse depth, Gaussian of pl_blur x image width). AbsRel ~ 0.1
    # on the synthetic frames, the usual figure of monocular KITTI depth networks.
    pl_noise: float = 0.06           # relative (log-depth) error std at 0 m
    pl_noise_per_m: float = 0.003    # ... growing by this much per metre of depth
    pl_corr: float = 0.02            # correlation length of the error field, fraction of the image width
    pl_frame_share: float = 0.3      # share of the error variance common to the whole frame (global scale error)
    pl_blur: float = 0.006           # boundary blur (Gaussian sigma), fraction of the image width


@dataclass(frozen=True)
class DetectorConfig:
    """BEV heatmap detector (paper Sec. III-B)."""
    classes: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")   # KITTI detection classes
    bev_channels: int = 32           # shallow 2D CNN width
    bev_layers: int = 3
    mlp_hidden: int = 64             # the two 2-layer MLPs
    top_k: int = 50                  # peaks taken from the heatmap
    pos_radius: float = 1.0          # the paper: positive within 1 m of a GT centre
    neg_radius: float = 2.0          # the paper: negative beyond 2 m
    obj_threshold: float = 0.2       # the paper: objectness threshold at stage 3 / inference
    nms_iou: float = 0.7             # the paper: NMS IoU threshold
    max_boxes: int = 20              # boxes kept after NMS and fed to the fusion
    heatmap_min_sigma: float = 0.8   # CenterPoint Gaussian radius floor, in BEV cells
    # how the head sees F3D's heights: "mean" (the paper: average pooling over Z') or "heights"
    # (a diagnostic we added: the Z' layers stacked as channels, docs/chain.md)
    bev_pool: str = "mean"


@dataclass(frozen=True)
class FusionConfig:
    """Box tokens + deformable 3D cross-attention (paper Sec. III-C)."""
    dim: int = 48                    # query width (= latent channels by default)
    heads: int = 4                   # M
    points: int = 8                  # K sampling points per head
    offset_scale: float = 2.0        # initial offset spread, voxels of the fused level
    level: int = 3                   # U-Net level fused into: 1 lifting grid, 2 its half, 3 the latent (the paper)
    footprint_margin: float = 0.5    # metres added around a box when splatting back
    # stage-3 training only (our choice): each ground-truth box joins the predicted boxes fed to
    # the fusion with probability gt_mix_prob, jittered by gt_jitter = (centre x/y sigma m,
    # centre z sigma m, log-size s, yaw sigma rad; the size is scaled by one factor per box,
    # exp(s * the mean of three standard normals), a log-size std of s / sqrt(3)); its objectness is drawn uniformly in
    # (obj_threshold, 1). 0 turns it off. Evaluation never sees ground truth (fusion_mode "gt" aside).
    gt_mix_prob: float = 0.5
    gt_jitter: tuple[float, float, float, float] = (0.5, 0.2, 0.1, 0.2)


@dataclass(frozen=True)
class LossConfig:
    ce: float = 1.0                  # class-weighted cross-entropy (MonoScene)
    sem_scal: float = 1.0            # MonoScene scene-class affinity, semantic
    geo_scal: float = 1.0            # MonoScene scene-class affinity, geometric
    depth: float = 1.0               # depth-bin cross-entropy (EDD depth decoder)
    det_obj: float = 1.0             # L_obj
    det_reg: float = 1.0             # L_reg
    det_cls: float = 1.0             # L_cls
    det_heatmap: float = 1.0         # Gaussian focal loss on the dense heatmap (our choice)
    reg_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)  # p(3), s(3), sin, cos
    # stage 3 (our choice): the detection terms (weighted as above) times det_stage3 keep flowing
    # into the backbone while the frozen head's weights stay fixed, so the boxes the fusion
    # reads stay current as F3D moves; 0 = the paper's literal stage 3 (SSC terms only)
    det_stage3: float = 1.0


@dataclass(frozen=True)
class TrainConfig:
    epochs: tuple[int, int, int] = (5, 10, 10)   # the paper: stages 1 / 2 / 3
    steps: tuple[int, int, int] | None = None     # if set, optimiser steps per stage instead of epochs
    batch_size: int = 1
    lr: float = 1e-4                 # MonoScene
    weight_decay: float = 1e-4       # MonoScene
    grad_clip: float = 10.0
    stage2_backbone: bool = True     # train the backbone with the head in stage 2 (False: frozen)
    schedule: str = "cosine"         # per stage: linear warm-up, then cosine decay to 0 ("constant": off)
    warmup: float = 0.05             # fraction of a stage's steps spent warming up
    seed: int = 0
    num_workers: int = 0
    bf16: bool | None = None         # autocast: None = bf16 on CUDA, float32 on CPU; True = bf16 (CPU needs AMX/AVX-512-BF16)
    compile: bool = False            # torch.compile the model for training (measured: does not pay within a CPU demo)
    stream_reuse: int = 1            # a streamed scene is used this many times (1: a new scene at every step)
    det_stream_reuse: int = 1        # the same for the detection stream (stage 2), whose steps cost less than a frame
    stream_edge_rays: bool = False   # supersampled streamed images (lite: 2 x 2 rays a pixel): also the renderer's edge rays (2x
                                     # the camera's cost; True: the images of docs/ablation/xeon_before_round15 and of
                                     # the checkpoints shipped before round 17; a stream rendered at 1 ray a pixel,
                                     # full, always has them)
    flip: float = 0.5                # probability of a left-right flip of a training frame (data/augment.py; MonoScene's 0.5)


@dataclass(frozen=True)
class Config:
    preset: str = "lite"
    grid: GridConfig = field(default_factory=GridConfig)
    image: ImageConfig = field(default_factory=ImageConfig)
    edd: EDDConfig = field(default_factory=EDDConfig)
    unet: UNetConfig = field(default_factory=UNetConfig)
    det: DetectorConfig = field(default_factory=DetectorConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _lite() -> Config:
    # a CPU budget of a few hundred steps per stage (stage 2 is the cheapest); lr 1e-3 (see training.py).
    # Output grid 128x128x16 (0.4 m) from the 64x64x8 lifting grid through the sub-voxel head
    # (unet3d.py). U-Net numbers chosen for the CPU (docs/model.md has the measurements): no
    # Process block on the lifting grid and Process(1, 2, 3, 3) on the half grid keep the latent's
    # receptive field at MonoScene's 43 lifting voxels with one block instead of three on the
    # 8x larger grid; Bottleneck inner widths >= 16; latent 96 wide (a batch-1 transposed conv
    # from 16x16x2 reaches oneDNN only above 80 channels); head 16 wide, one conv per branch,
    # dilations (1, 3) (as far as (1, 2, 3) with one conv per branch: 4 lifting voxels, MonoScene's
    # head 7), three 16-wide convs instead of seven 8-wide ones. Fusion on the half grid (1.6 m voxels: a car is ~3 x 1 voxels; the
    # latent's are 3.2 m). Depth: 64 LID bins on [2, 52] m (0.94 m wide at 20 m, 1.5 m at 50 m;
    # the farthest in-view voxel is ~50.5 m ahead).
    return Config(
        preset="lite",
        grid=GridConfig(scale=2, lift_divisor=2),
        edd=EDDConfig(depth_bins=64, depth_max=52.0),
        unet=UNetConfig(channels=(16, 32, 96), head_channels=16, head_branch_convs=1, head_dilations=(1, 3),
                        head_upsample="shuffle", process_dilations=((), (1, 2, 3, 3)), reduction=2, inner_min=16),
        fusion=FusionConfig(level=2),
        # a new SSC scene every step (a lite frame costs 0.8 of a step since round 15, and the worker
        # keeps up); a detection scene serves 2 steps (stage 2's steps cost less than a frame)
        train=TrainConfig(steps=(200, 500, 200), lr=1e-3, stream_reuse=1, det_stream_reuse=2))


def _full() -> Config:
    return Config(
        preset="full",
        grid=GridConfig(scale=1, lift_divisor=2),            # lift at 128x128x16, latent 32x32x4 (1/8)
        image=ImageConfig(resize=1.0),                        # 1220 x 370
        edd=EDDConfig(enc_channels=(32, 64, 128, 256), dec_channels=128, feat_channels=64,
                      lift_scales=(1, 2, 4, 8), depth_bins=64),
        unet=UNetConfig(channels=(64, 128, 256), head_upsample="shuffle"),   # MonoScene's KITTI widths; sub-voxel head
        det=DetectorConfig(bev_channels=128, mlp_hidden=256),
        fusion=FusionConfig(dim=256),
        train=TrainConfig(batch_size=1),
    )


PRESETS = {"lite": _lite, "full": _full}


def get_config(preset: str = "lite", *, scale: int | None = None) -> Config:
    """Return a preset, optionally with another grid divisor (``--scale 1|2|4``)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    cfg = PRESETS[preset]()
    if scale is not None:
        if scale not in (1, 2, 4):
            raise ValueError(f"--scale must be 1, 2 or 4 (grid divisor), got {scale}")
        # the lifting grid is half the output grid (the sub-voxel head predicts at 2x), except at
        # scale 4 where that would leave Z = 4 for the two U-Net downsamplings
        lift_div = 1 if scale == 4 else 2
        cfg = dataclasses.replace(cfg, grid=dataclasses.replace(cfg.grid, scale=scale, lift_divisor=lift_div))
    validate(cfg)
    return cfg


def override(cfg: Config, path: str, value: Any) -> Config:
    """Return ``cfg`` with one dotted field replaced, e.g. ``override(cfg, "train.lr", 1e-3)``."""
    head, _, rest = path.partition(".")
    if not hasattr(cfg, head):
        raise KeyError(f"config has no field {head!r} (in {path!r})")
    if rest:
        return dataclasses.replace(cfg, **{head: override(getattr(cfg, head), rest, value)})
    old = getattr(cfg, head)
    if isinstance(old, tuple) and isinstance(value, str):
        value = tuple(type(old[0])(v) for v in value.split(","))
    elif isinstance(old, bool) and isinstance(value, str):
        value = value.lower() in ("1", "true", "yes")
    elif isinstance(old, (int, float, str)) and isinstance(value, str):
        value = type(old)(value)
    return dataclasses.replace(cfg, **{head: value})


def parse_overrides(cfg: Config, items: list[str] | None) -> Config:
    """Apply ``KEY=VALUE`` strings (CLI ``--set train.lr=3e-4``)."""
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        cfg = override(cfg, k.strip(), v.strip())
    validate(cfg)
    return cfg


def validate(cfg: Config) -> None:
    g = cfg.grid
    for d, full in zip(g.dims, FULL_DIMS):
        if d * g.scale != full:
            raise ValueError(f"grid.scale={g.scale} does not divide the 256x256x32 grid")
    for d in g.lift_dims:
        if d % 4:
            raise ValueError(f"lifting grid {g.lift_dims} must be divisible by 4 (two U-Net downsamplings)")
    if g.dims[0] // g.lift_dims[0] not in (1, 2):
        raise ValueError(f"grid.lift_divisor={g.lift_divisor}: the U-Net head reaches 1x or 2x its lifting grid")
    if cfg.edd.lift_depth not in LIFT_DEPTHS:
        raise ValueError(f"edd.lift_depth={cfg.edd.lift_depth!r}: expected one of {LIFT_DEPTHS}")
    if cfg.det.bev_pool not in BEV_POOLS:
        raise ValueError(f"det.bev_pool={cfg.det.bev_pool!r}: expected one of {BEV_POOLS}")
    u = cfg.unet
    if u.head_upsample not in ("shuffle", "transpose") or u.head_branch_convs not in (1, 2) or u.reduction < 1 \
            or u.inner_min < 1:
        raise ValueError(f"unet.head_upsample={u.head_upsample!r} ('shuffle' | 'transpose'), head_branch_convs="
                         f"{u.head_branch_convs} (1 | 2), reduction={u.reduction} (>= 1)")
    if len(u.process_dilations) != 2 or any(d < 1 for lvl in u.process_dilations for d in lvl):
        raise ValueError(f"unet.process_dilations={u.process_dilations}: two levels of positive dilations")
    if cfg.fusion.level not in (1, 2, 3):
        raise ValueError(f"fusion.level={cfg.fusion.level}: 1 (lifting grid), 2 (half) or 3 (latent)")
    if cfg.fusion.dim <= 0 or cfg.fusion.dim % cfg.fusion.heads:
        raise ValueError(f"fusion.dim={cfg.fusion.dim} must be positive and divisible by fusion.heads={cfg.fusion.heads}")
    if cfg.det.pos_radius >= cfg.det.neg_radius:
        raise ValueError("det.pos_radius must be below det.neg_radius")
    if not 0.0 <= cfg.train.flip <= 1.0:
        raise ValueError(f"train.flip={cfg.train.flip} must be a probability in [0, 1]")
    if not 0.0 <= cfg.fusion.gt_mix_prob <= 1.0:
        raise ValueError(f"fusion.gt_mix_prob={cfg.fusion.gt_mix_prob} must be in [0, 1]")
    if len(cfg.fusion.gt_jitter) != 4 or any(v < 0 for v in cfg.fusion.gt_jitter):
        raise ValueError(f"fusion.gt_jitter={cfg.fusion.gt_jitter}: expected 4 non-negative sigmas "
                         "(centre x/y m, centre z m, log size, yaw rad)")
    u = cfg.unet
    if min(u.pl_noise, u.pl_noise_per_m, u.pl_corr, u.pl_blur) < 0 or not 0 <= u.pl_frame_share <= 1:
        raise ValueError("unet.pl_noise, pl_noise_per_m, pl_corr, pl_blur must be >= 0 and pl_frame_share in [0, 1]")


def config_from_dict(d: dict[str, Any]) -> Config:
    """Inverse of ``Config.to_dict`` (lists become tuples, nested ones too); used by checkpoints."""
    def tuples(v):
        return tuple(tuples(x) for x in v) if isinstance(v, (list, tuple)) else v

    def build(klass, values):
        kwargs = {}
        for f in dataclasses.fields(klass):
            if f.name not in values:
                continue
            v = values[f.name]
            if dataclasses.is_dataclass(f.default_factory() if f.default_factory is not dataclasses.MISSING else None):
                v = build(type(f.default_factory()), v)
            elif isinstance(v, list):
                v = tuples(v)
            kwargs[f.name] = v
        return klass(**kwargs)
    return build(Config, d)
