"""Section 10's second half: the object branch at a larger budget.  Setting I (stage 2: 500
detection steps, stage 3: 3300 joint steps) against III (=SSC) (stage 1 continued for the same
3300 steps), the diagnostics I (no fusion) and I (GT boxes), all branched from one stage-1
checkpoint (the one ``ssc_curve.py``'s runs share; start weights checked equal); seed 0 only.
Prints one JSON object.

    # RUNL/seed0 starts from a copy of ssc_curve.py's RUN/seed0/runs/seed0/stage1
    python -m ocsop_lite ablation --data DATA --out RUNL/seed0 --seeds 1 --first-seed 0 --stream \\
        --threads 1 --resume --arms "III (=SSC)" I "I (no fusion)" "I (GT boxes)" \\
        --set train.steps=200,500,3300 --set train.num_workers=1
    python docs/chain/long_budget.py RUNL/seed0/ablation.json

One seed gives differences, not results: the ablation's rule needs several seeds (a result
when the mean exceeds its std and every seed has the same sign).  For scale, the shipped
three-seed ablation (200 stage-3 steps, the Xeon) is quoted beside them from
docs/ablation/ablation.json."""
import json
import sys
from pathlib import Path

from runs import by_seed, paired_by_seed, scores_and_detection

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = "shipped ablation, seeds 0-2 (200 stage-3 steps, another machine)"
doc = json.load(open(sys.argv[1]))
shipped = json.load(open(ROOT / "docs" / "ablation" / "ablation.json"))
arms = ("I", "III (=SSC)", "I (no fusion)", "I (GT boxes)")
recs = {a: by_seed([doc], a) for a in arms}
fig = {a: {s: scores_and_detection(r) for s, r in recs[a].items()} for a in arms}
seeds = sorted(recs["I"])
same_start = all(recs["I"][s]["start_sha256"] == recs["III (=SSC)"][s]["start_sha256"] for s in seeds)
out = {"seeds": seeds, "steps": doc["steps"], "same_start_weights": same_start, "arms": {}, "differences": {},
       SHIPPED: {}}
for a in arms:
    for s in seeds:
        out["arms"][f"{a}, seed {s}"] = {k: round(v, 3) for k, v in fig[a][s].items()}
        out["arms"][f"{a}, seed {s}"]["train seconds"] = recs[a][s].get("train_seconds")
for name, a, b in (("I - III (=SSC)", "I", "III (=SSC)"), ("I - I (no fusion)", "I", "I (no fusion)"),
                   ("I (GT boxes) - I", "I (GT boxes)", "I")):
    for s in seeds:                        # one seed: the differences themselves (no spread to test)
        out["differences"][f"{name}, seed {s}"] = {k: round(fig[a][s][k] - fig[b][s][k], 3)
                                                   for k in fig[a][s] if k in fig[b][s]}
    sa, sb = by_seed([shipped], a), by_seed([shipped], b)
    out[SHIPPED][name] = paired_by_seed(sa, sb, sorted(sa), scores_and_detection)   # the ablation's rule
print(json.dumps(out, indent=1))
