"""Summarise the BEV-input runs: setting I with the detection head reading F3D's Z' layers stacked
as channels (``--set det.bev_pool=heights``) against the same protocol with the paper's mean over
Z' (the preset), both on the same machine and branching from the same stage-1 checkpoints; per
seed and paired.  Prints one JSON object.

    python -m ocsop_lite ablation --data DATA --out RUN/edd_seedS --seeds 1 --first-seed S --stream \
        --threads 1 --arms I "III (=SSC)" "I (no fusion)" "I (GT boxes)"
    mkdir -p RUN/hts_seedS/runs/seedS && cp -r RUN/edd_seedS/runs/seedS/stage1 RUN/hts_seedS/runs/seedS/
    python -m ocsop_lite ablation --data DATA --out RUN/hts_seedS --seeds 1 --first-seed S --stream \
        --threads 1 --arms I "I (no fusion)" --resume --set det.bev_pool=heights
    python docs/chain/bev_heights.py RUN/edd_seed{0,1,2} -- RUN/hts_seed{0,1,2}          > bev_heights.json

The same along the depth estimate (section 7's estimate runs, both with --set edd.lift_depth=estimate):

    python docs/chain/bev_heights.py RUN/est_seed{0,1,2} -- RUN/hest_seed{0,1,2}         > bev_heights_estimate.json

``--resume`` takes the copied stage 1 as it is (its weights: the stage-1 checkpoints' sha256 are
compared below), so per seed one thing changes: the head's input, hence its first convolution
(C x Z' = 128 input channels instead of C = 16) and, through the seed rule's one generator per
module, the detector's other initial weights.  The EDD, U-Net and fusion start from the same
weights; the streamed scenes, validation frames, steps and learning-rate rule are the same.
Paired differences follow the ablation's rule (``report_tables.paired_difference``)."""
import hashlib
import json
import sys
from pathlib import Path

from runs import by_seed, paired_by_seed, scores_and_detection, summary

cut = sys.argv.index("--")
old_dirs, new_dirs = [Path(p) for p in sys.argv[1:cut]], [Path(p) for p in sys.argv[cut + 1:]]
old = [json.load(open(p / "ablation.json")) for p in old_dirs]      # the mean over Z' (the paper)
new = [json.load(open(p / "ablation.json")) for p in new_dirs]      # the Z' layers as channels


figures = scores_and_detection


def stage1_sha(run_dir, seed):
    return hashlib.sha256((run_dir / "runs" / f"seed{seed}" / "stage1" / "stage1.pt").read_bytes()).hexdigest()


seeds = sorted({r["seed"] for d in new for r in d["records"]["I"]})
rec_new = {arm: by_seed(new, arm) for arm in new[0]["records"]}
rec_old = {arm: by_seed(old, arm) for arm in old[0]["records"]}
seed_dir = {d["seeds"][0]: p for d, p in zip(new, new_dirs)}, {d["seeds"][0]: p for d, p in zip(old, old_dirs)}
out = {"seeds": seeds, "steps": new[0]["steps"], "choices_new": new[0]["choices"],
       "same_stage1_checkpoint": all(stage1_sha(seed_dir[0][s], s) == stage1_sha(seed_dir[1][s], s) for s in seeds),
       "same_object_branch_start": {"note": "False expected: the detector's first convolution differs in shape",
                                    "equal": [rec_new["I"][s]["object_branch_start_sha256"]
                                              == rec_old["I"][s]["object_branch_start_sha256"] for s in seeds]},
       "arms": {}, "paired": {}}
for arm in rec_new:
    out["arms"][f"{arm}, head reads the heights"] = summary([rec_new[arm][s] for s in seeds], figures)
for arm in rec_old:
    out["arms"][f"{arm}, head reads the mean over Z' (the paper)"] = summary([rec_old[arm][s] for s in seeds], figures)


def paired(name, a, b):
    out["paired"][name] = paired_by_seed(a, b, seeds, figures)


paired("I: heights - mean", rec_new["I"], rec_old["I"])
paired("I (no fusion): heights - mean", rec_new["I (no fusion)"], rec_old["I (no fusion)"])
paired("heights: I - III (=SSC)", rec_new["I"], rec_old["III (=SSC)"])
paired("mean: I - III (=SSC)", rec_old["I"], rec_old["III (=SSC)"])
paired("heights: I - I (no fusion)", rec_new["I"], rec_new["I (no fusion)"])
paired("mean: I - I (no fusion)", rec_old["I"], rec_old["I (no fusion)"])
paired("heights: I (no fusion) - III (=SSC)", rec_new["I (no fusion)"], rec_old["III (=SSC)"])
out["wall_seconds_per_seed"] = {"heights (stage 1 resumed)": [d["wall_seconds"] for d in new],
                                "mean": [d["wall_seconds"] for d in old]}
print(json.dumps(out, indent=1))
