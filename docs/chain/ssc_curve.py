"""Section 10: how far SSC steps carry the lite model.  Setting III trained on the SSC loss
alone for 400, 1900, 3500 and 8000 steps in all (stage 1's 200 + a continuation of 200, 1700,
3300 and 7800), one seed, every point from the same stage-1 checkpoint, by the ablation's
learning-rate rule (each phase its own warm-up + cosine to 0), scored as the ablation scores.
Prints one JSON object.

    python -m ocsop_lite ablation --data DATA --out RUN/seed0 --seeds 1 --first-seed 0 --stream \\
        --threads 1 --arms "III (=SSC)" "III (=total)" --set train.steps=200,1500,200 \\
        --set train.num_workers=1
    # RUN8/seed0 and RUNL/seed0 start from a copy of RUN/seed0/runs/seed0/stage1 (the same
    # start weights, checked below)
    python -m ocsop_lite ablation --data DATA --out RUN8/seed0 --seeds 1 --first-seed 0 --stream \\
        --threads 1 --resume --arms "III (=total)" --set train.steps=200,7600,200 \\
        --set train.num_workers=1
    # RUNL: long_budget.py's run (I and III (=SSC) at 3300 stage-3 steps); its III (=SSC) is the 3500 point
    python docs/chain/ssc_curve.py RUN/seed0/ablation.json RUNL/seed0/ablation.json RUN8/seed0/ablation.json

DATA: ``make-data --out DATA --frames 0 --val-frames 16 --seed 0`` (the demo's 16 validation
frames).  "gain per doubling": each figure's change between neighbouring points divided by
log2 of their step ratio.  "extrapolated steps to target": where the line through the last two
points (against log2 steps) reaches issue 11's targets; an extrapolation, not a measurement."""
import json
import math
import sys

from runs import scores

TARGETS = {"lite miou": 15.0, "official miou": 8.0, "official iou": 30.0}
docs = [json.load(open(p)) for p in sys.argv[1:]]


def ssc_steps(doc, rec) -> int:
    """Stage 1's steps plus the record's continuation."""
    s1 = next(r for r in doc["stage1"] if r["seed"] == rec["seed"])
    return s1["phases"]["stage1"]["steps"] + rec["phases"]["continue"]["steps"]


points, starts = {}, set()
for doc in docs:
    for arm in ("III (=SSC)", "III (=total)"):
        for rec in doc["records"].get(arm, []):
            n = ssc_steps(doc, rec)
            starts.add(rec["start_sha256"])
            points[n] = {"ssc steps": n, "arm": arm, "seed": rec["seed"],
                         "continuation seconds": rec["phases"]["continue"]["seconds"],
                         **{k: round(v, 3) for k, v in scores(rec).items()}}
steps = sorted(points)
out = {"seed": sorted({p["seed"] for p in points.values()}), "same_start_weights": len(starts) == 1,
       "points": [points[n] for n in steps], "gain per doubling": {}, "extrapolated steps to target": {}}


def gain(k, a, b) -> float:
    """Change of figure k from a to b steps per doubling of the steps."""
    return (points[b][k] - points[a][k]) / math.log2(b / a)


for k in ("lite miou", "lite miou_obj", "lite miou_bg", "official iou", "official miou", "official miou_obj",
          "official car", "depth absrel"):
    out["gain per doubling"][k] = [round(gain(k, a, b), 3) for a, b in zip(steps, steps[1:])]
a, b = steps[-2], steps[-1]
for k, target in TARGETS.items():
    slope = gain(k, a, b)
    have = points[b][k]
    out["extrapolated steps to target"][k] = {
        "target": target, "at last point": have, "last gain per doubling": round(slope, 3),
        "steps": (None if slope <= 0 else int(round(b * 2 ** ((target - have) / slope)))) if have < target else b}
print(json.dumps(out, indent=1))
