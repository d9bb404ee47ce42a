"""The detector link, one step further: the same head as ``oracle_detector.py``, trained and
scored the same way, on what a trained main branch predicts instead of the true labels: the
softmax class probabilities of a frozen setting-III model (its 3D U-Net's completed volume),
averaged over each lifting voxel's 2 x 2 x 2 output voxels.  Prints one JSON object.

    python docs/chain/predicted_detector.py DATA SEED CHECKPOINT [STEPS [POOL]]
    # CHECKPOINT: the seed's III (=SSC) model, RUN/edd_seedS/runs/seedS/III_SSC/continue.pt

It asks whether a detector reading the main branch's completed volume (a route that leaves the
paper, whose head reads F3D) would find the objects that F3D hides: the input lies between
F3D (recall 0.11, section 7) and the truth (0.98 with classes, 0.78 geometry only, section 8).
The III model is frozen (eval mode, no gradient): only the head learns, as in
``oracle_detector.py`` (stage 2's stream, rule, steps and scoring; POOL is ``det.bev_pool``)."""
import dataclasses
import json
import sys

from ocsop_lite import threads

threads.tune_allocator()
threads.configure(1)

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from oracle_detector import OracleDetector, train_and_score  # noqa: E402
from ocsop_lite.checkpoint import model_from_checkpoint  # noqa: E402
from ocsop_lite.config import get_config  # noqa: E402
from ocsop_lite.model.ocsop import _seeded, build_detector  # noqa: E402


class PredictedDetector(OracleDetector):
    """``OracleDetector`` whose input is a frozen SSC model's class probabilities."""

    def __init__(self, detector, cfg, ssc_model):
        super().__init__(detector, cfg)
        self.ssc = ssc_model.eval().requires_grad_(False)

    def train(self, mode=True):
        super().train(mode)
        self.ssc.eval()                                       # frozen, BatchNorm statistics included
        return self

    def forward(self, batch, stage=2):
        with torch.no_grad():
            probs = self.ssc(batch, stage=1)["ssc_logits"].softmax(dim=1)     # (B, 20, X, Y, Z)
            r = probs.shape[2] // self.lift_dims[0]
            f = F.avg_pool3d(probs, r) if r > 1 else probs                   # (B, 20, X', Y', Z')
        gt = batch.get("boxes") if self.training else None
        return {"det": self.detector(f, gt_boxes=gt)}


def main(data, seed, checkpoint, steps=None, pool="mean"):
    cfg = get_config("lite")
    cfg = dataclasses.replace(cfg, det=dataclasses.replace(cfg.det, bev_pool=pool))
    steps = cfg.train.steps[1] if steps is None else steps
    ssc, ssc_cfg, ck = model_from_checkpoint(checkpoint)
    if ck.get("setting") != "III":
        raise SystemExit(f"{checkpoint}: expected a setting-III checkpoint, got {ck.get('setting')}")
    wide = dataclasses.replace(cfg, edd=dataclasses.replace(cfg.edd, feat_channels=20))
    det = _seeded(seed, "detector", lambda: build_detector(wide, "I"))
    model = PredictedDetector(det, cfg, ssc)
    return {"seed": seed, "steps": steps, **train_and_score(model, det, cfg, data, seed, steps), "bev_pool": pool,
            "input": "softmax of a frozen III (=SSC) model, averaged to the lifting grid (B, 20, 64, 64, 8)"}


if __name__ == "__main__":
    a = sys.argv
    print(json.dumps(main(a[1], int(a[2]), a[3], int(a[4]) if len(a) > 4 else None, a[5] if len(a) > 5 else "mean"),
                     indent=1))
