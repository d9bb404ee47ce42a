"""The detector link: the BEV heatmap detector of setting I trained and scored on a perfect
input, the true semantic occupancy, instead of F3D.  Prints one JSON object.

    python docs/chain/oracle_detector.py DATA SEED [STEPS [INPUT]]   # DATA: the ablation's validation frames

What changes against setting I's stage 2 (the shipped ablation): only the detector's input.
F3D (16 lifted channels on the 64 x 64 x 8 lifting grid) is replaced by the class shares of the
ground-truth labels on the same grid: the 128 x 128 x 16 target as one-hot over the 20 classes
(unknown voxels, 255, count in none), averaged over each 2 x 2 x 2 block -> (B, 20, 64, 64, 8).
That input holds the whole scene, the parts the camera does not see included: an upper bound.
INPUT "occupancy" (default "classes") keeps only the geometry: one channel, the share of each
lifting voxel's output voxels that are occupied (any class but empty, 0), no semantics.
Everything else is stage 2's: the head of ``build_detector`` (the preset's widths, top-K,
radii, the GT-cell insertion while training) with 20 input channels (1 for "occupancy"), seeded by the seed rule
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
from ocsop_lite.model.ocsop import OCSOP, _seeded, build_detector  # noqa: E402
from ocsop_lite.training import batches, lr_at, stage_loss  # noqa: E402


def true_class_shares(target: torch.Tensor, lift_dims) -> torch.Tensor:
    """Labels (B, X, Y, Z) of the output grid -> (B, 20, X', Y', Z'): the share of each lifting
    voxel's output voxels in each class (255 in none)."""
    B = target.shape[0]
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


INPUTS = {"classes": (true_class_shares, 20), "occupancy": (true_occupancy_share, 1)}


class OracleDetector(torch.nn.Module):
    """``model(batch, stage=2)["det"]`` and ``select_boxes`` as setting I has them, on the true class shares."""

    def __init__(self, detector, cfg, make_input=true_class_shares):
        super().__init__()
        self.detector, self.lift_dims, self.make_input = detector, cfg.grid.lift_dims, make_input
        self.obj_threshold, self.nms_iou, self.max_boxes = cfg.det.obj_threshold, cfg.det.nms_iou, cfg.det.max_boxes

    def forward(self, batch, stage=2):
        f = self.make_input(batch["target"], self.lift_dims)
        gt = batch.get("boxes") if self.training else None
        return {"det": self.detector(f, gt_boxes=gt)}

    select_boxes = OCSOP.select_boxes


def main(data, seed, steps=None, inp="classes"):
    make_input, channels = INPUTS[inp]
    cfg = get_config("lite")
    steps = cfg.train.steps[1] if steps is None else steps
    # setting I's head from the one place it is wired; build_detector reads its input width from
    # edd.feat_channels (F3D's width), here the oracle input's
    wide = dataclasses.replace(cfg, edd=dataclasses.replace(cfg.edd, feat_channels=channels))
    det = _seeded(seed, "detector", lambda: build_detector(wide, "I"))
    model = OracleDetector(det, cfg, make_input)
    _, _, val = datasets(cfg, data, train=False)
    stream = SyntheticStream(cfg, seed, reuse=cfg.train.det_stream_reuse)   # the det stream's scenes, targets made
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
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
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        opt.step()
        losses.append({k: round(float(v.detach()), 4) for k, v in loss.items()})
    train_s = time.perf_counter() - t0
    res = detection_summary(evaluate_detection(model, val, collate, cfg))
    return {"seed": seed, "steps": steps, "train_seconds": round(train_s, 1),
            "input": inp, "after_stage2": res,
            "loss_last10": {k: round(sum(x[k] for x in losses[-10:]) / 10, 4) for k in losses[-1]}}


if __name__ == "__main__":
    a = sys.argv
    print(json.dumps(main(a[1], int(a[2]), int(a[3]) if len(a) > 3 else None, a[4] if len(a) > 4 else "classes"), indent=1))
