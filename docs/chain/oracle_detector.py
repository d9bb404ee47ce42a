"""The detector link: the BEV heatmap detector of setting I trained and scored on a perfect
input, the true semantic occupancy, instead of F3D.  Prints one JSON object.

    python docs/chain/oracle_detector.py DATA SEED [STEPS [INPUT [POOL]]]   # DATA: the ablation's validation frames

What changes against setting I's stage 2 (the shipped ablation): only the detector's input.
F3D (16 lifted channels on the 64 x 64 x 8 lifting grid) is replaced by the class shares of the
ground-truth labels on the same grid: the 128 x 128 x 16 target as one-hot over the 20 classes
(unknown voxels, 255, count in none), averaged over each 2 x 2 x 2 block -> (B, 20, 64, 64, 8).
That input holds the whole scene, the parts the camera does not see included: an upper bound.
INPUT "occupancy" (default "classes") keeps only the geometry: one channel, the share of each
lifting voxel's output voxels that are occupied (any class but empty, 0), no semantics. INPUT
"position", a control, holds no scene at all: the voxel's normalised coordinates (3 channels), so
the head can only learn where objects usually are. INPUT "visible" holds only what one camera
sees: setting IV's pseudo-LiDAR occupancy of the rendered depth (1 where a back-projected pixel
lands, nothing behind the surfaces); "visible_estimate" the same from setting IV's depth
estimate (the rendered depth through ``lifting.noisy_depth``, AbsRel about 0.1).
Everything else is stage 2's: the head of ``build_detector`` (the preset's widths, top-K,
radii, the GT-cell insertion while training) with 20 input channels (1 for "occupancy"); POOL (default
"mean", the paper) is ``det.bev_pool``, "heights" making the head read the Z' layers as channels; seeded by the seed rule
(``module_seed(seed, "detector")``); the seed's stream with each scene used twice, in stage 2's
item order (the same scenes and flips as the ablation's stage 2, with the targets made too);
AdamW at the preset's lr, weight decay and gradient clip, stage 2's warm-up + cosine rule over
STEPS (default the preset's stage-2 steps, 500); one stream worker.  Scored as the ablation
scores I after stage 2 (``inference.evaluate_detection``: candidate recall within 1 m, Car BEV
AP|R40 at IoU 0.5 after the objectness threshold and NMS) on the validation frames."""
import dataclasses
import json
import sys
import time

from ocsop_lite import threads

threads.tune_allocator()
threads.configure(1)

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from ocsop_lite.config import get_config  # noqa: E402
from ocsop_lite.data.dataset import collate  # noqa: E402
from ocsop_lite.data.synthetic.stream import SyntheticStream  # noqa: E402
from ocsop_lite.experiments import datasets, detection_summary  # noqa: E402
from ocsop_lite.inference import evaluate_detection  # noqa: E402
from ocsop_lite.model.lifting import pseudo_lidar_occupancy  # noqa: E402
from ocsop_lite.model.ocsop import OCSOP, _seeded, build_detector, build_model  # noqa: E402
from ocsop_lite.training import batches, lr_at, stage_loss  # noqa: E402


def true_class_shares(target: torch.Tensor, lift_dims) -> torch.Tensor:
    """Labels (B, X, Y, Z) of the output grid -> (B, 20, X', Y', Z'): the share of each lifting
    voxel's output voxels in each class (255 in none)."""
    known = target != 255
    onehot = F.one_hot(torch.where(known, target, torch.zeros_like(target)).long(), 20).float()   # (B, X, Y, Z, 20)
    onehot = onehot * known[..., None]
    onehot = onehot.permute(0, 4, 1, 2, 3)                                        # (B, 20, X, Y, Z)
    r = target.shape[1] // lift_dims[0]
    return F.avg_pool3d(onehot, r) if r > 1 else onehot                            # (B, 20, X', Y', Z')


def true_occupancy_share(target: torch.Tensor, lift_dims) -> torch.Tensor:
    """Labels (B, X, Y, Z) -> (B, 1, X', Y', Z'): the share of each lifting voxel's output voxels
    that are occupied (known and not empty)."""
    occ = ((target != 255) & (target != 0)).float()[:, None]                      # (B, 1, X, Y, Z)
    r = target.shape[1] // lift_dims[0]
    return F.avg_pool3d(occ, r) if r > 1 else occ                                  # (B, 1, X', Y', Z')


def position_only(target: torch.Tensor, lift_dims) -> torch.Tensor:
    """A control that holds no scene: (B, 3, X', Y', Z') the voxel's normalised x, y, z in [-1, 1].
    What the head finds from it is the prior of where objects usually are."""
    B = target.shape[0]
    axes = [torch.linspace(-1.0, 1.0, n) for n in lift_dims]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"))                      # (3, X', Y', Z')
    return grid[None].expand(B, *grid.shape).contiguous()                         # (B, 3, X', Y', Z')


def visible_surfaces(depth: torch.Tensor, batch: dict, cfg) -> torch.Tensor:
    """A depth map (B, H, W) -> (B, 1, X', Y', Z'): setting IV's pseudo-LiDAR occupancy on the
    lifting grid, 1 where a back-projected pixel lands: the surfaces one camera sees, nothing
    behind them."""
    g = cfg.grid
    return pseudo_lidar_occupancy(depth, K=batch["K"], T_velo_2_cam=batch["T_velo_2_cam"], dims=g.lift_dims,
                                  voxel_size=g.lift_voxel_size, origin=g.origin, img_w=cfg.image.crop_w,
                                  img_h=cfg.image.crop_h)                          # (B, 1, X', Y', Z')


_IV = {}


def estimated_depth(batch: dict, cfg) -> torch.Tensor:
    """(B, H, W): the rendered depth through setting IV's error model (``OCSOP.external_depth``:
    ``lifting.noisy_depth`` with the preset's parameters, seeded per frame; AbsRel about 0.1)."""
    if "model" not in _IV:
        _IV["model"] = build_model(cfg, "IV")
    return _IV["model"].external_depth(batch)


# INPUT -> (input of a batch, channels); the label inputs see batch["target"], the visible ones a depth map
INPUTS = {"classes": (lambda b, cfg: true_class_shares(b["target"], cfg.grid.lift_dims), 20),
          "occupancy": (lambda b, cfg: true_occupancy_share(b["target"], cfg.grid.lift_dims), 1),
          "position": (lambda b, cfg: position_only(b["target"], cfg.grid.lift_dims), 3),
          "visible": (lambda b, cfg: visible_surfaces(b["depth"], b, cfg), 1),
          "visible_estimate": (lambda b, cfg: visible_surfaces(estimated_depth(b, cfg), b, cfg), 1)}


class OracleDetector(torch.nn.Module):
    """``model(batch, stage=2)["det"]`` and ``select_boxes`` as setting I has them, on the true class shares."""

    def __init__(self, detector, cfg, make_input=INPUTS["classes"][0]):
        super().__init__()
        self.detector, self.cfg, self.lift_dims, self.make_input = detector, cfg, cfg.grid.lift_dims, make_input
        self.obj_threshold, self.nms_iou, self.max_boxes = cfg.det.obj_threshold, cfg.det.nms_iou, cfg.det.max_boxes

    def forward(self, batch, stage=2):
        f = self.make_input(batch, self.cfg)
        gt = batch.get("boxes") if self.training else None
        return {"det": self.detector(f, gt_boxes=gt)}

    select_boxes = OCSOP.select_boxes


def train_and_score(model, det, cfg, data, seed, steps) -> dict:
    """Train ``det`` (the head inside ``model``, its only trainable part) as stage 2 does for
    ``steps`` steps and score ``model`` on the validation frames of ``data``: {"train_seconds",
    "after_stage2", "loss_last10"}. The protocol of the module docstring; predicted_detector.py
    uses it too."""
    _, _, val = datasets(cfg, data, train=False)
    stream = SyntheticStream(cfg, seed, reuse=cfg.train.det_stream_reuse)   # the det stream's scenes, targets made
    opt = torch.optim.AdamW(det.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    t0, losses = time.perf_counter(), []
    model.train()
    for step, batch in batches(stream, 1, seed, 2, 0, collate, num_workers=1):
        if step >= steps:
            break
        for group in opt.param_groups:
            group["lr"] = lr_at(step, steps, cfg)
        loss = stage_loss(model(batch, stage=2), batch, cfg, 2, detector=det)
        opt.zero_grad(set_to_none=True)
        loss["total"].backward()
        torch.nn.utils.clip_grad_norm_(det.parameters(), cfg.train.grad_clip)
        opt.step()
        losses.append({k: round(float(v.detach()), 4) for k, v in loss.items()})
    train_s = time.perf_counter() - t0
    tail = losses[-10:]
    return {"train_seconds": round(train_s, 1),
            "after_stage2": detection_summary(evaluate_detection(model, val, collate, cfg)),
            "loss_last10": {k: round(sum(x[k] for x in tail) / len(tail), 4) for k in tail[-1]} if tail else {}}


def main(data, seed, steps=None, inp="classes", pool="mean"):
    make_input, channels = INPUTS[inp]
    cfg = get_config("lite")
    cfg = dataclasses.replace(cfg, det=dataclasses.replace(cfg.det, bev_pool=pool))
    steps = cfg.train.steps[1] if steps is None else steps
    # setting I's head from the one place it is wired; build_detector reads its input width from
    # edd.feat_channels (F3D's width), here the oracle input's
    wide = dataclasses.replace(cfg, edd=dataclasses.replace(cfg.edd, feat_channels=channels))
    det = _seeded(seed, "detector", lambda: build_detector(wide, "I"))
    model = OracleDetector(det, cfg, make_input)
    return {"seed": seed, "steps": steps, **train_and_score(model, det, cfg, data, seed, steps),
            "input": inp, "bev_pool": pool}


if __name__ == "__main__":
    a = sys.argv
    print(json.dumps(main(a[1], int(a[2]), int(a[3]) if len(a) > 3 else None, a[4] if len(a) > 4 else "classes",
                          a[5] if len(a) > 5 else "mean"), indent=1))
