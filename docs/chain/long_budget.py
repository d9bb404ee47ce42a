"""Section 10's second half: the object branch at a larger budget.  Setting I (stage 2: 500
detection steps, stage 3: 3300 joint steps) against III (=SSC) (stage 1 continued for the same
3300 steps), the diagnostics I (no fusion) and I (GT boxes), all branched from one stage-1
checkpoint per seed (start weights checked equal); seeds 0, 1 and 2 (seed 0 in round 12, from
a copy of ``ssc_curve.py``'s stage 1; seeds 1 and 2 in round 13, each training its own).
Prints one JSON object: per seed the figures, over the seeds the arms' mean / std and the
paired differences (with their per-seed values) by the ablation's rule (``runs.paired_by_seed``: a result when
the mean exceeds its std and every seed has the same sign).

    # RUNL/seed0 starts from a copy of ssc_curve.py's RUN/seed0/runs/seed0/stage1; S = 0, 1, 2
    python -m ocsop_lite ablation --data DATA --out RUNL/seedS --seeds 1 --first-seed S --stream \\
        --threads 1 --resume --arms "III (=SSC)" I "I (no fusion)" "I (GT boxes)" \\
        --set train.steps=200,500,3300 --set train.num_workers=1
    python docs/chain/long_budget.py RUNL/seed0/ablation.json RUNL/seed1/ablation.json RUNL/seed2/ablation.json

For scale, the shipped three-seed ablation (200 stage-3 steps, the Xeon) is quoted beside them
from docs/ablation/xeon_before_round15/ablation.json."""
import json
import sys

from runs import by_seed, paired_by_seed, scores_and_detection, summary, xeon_ablation

SHIPPED = "shipped ablation, seeds 0-2 (200 stage-3 steps, another machine)"
docs = [json.load(open(p)) for p in sys.argv[1:]]          # one ablation.json per seed (or a merged one)
if any(d["steps"] != docs[0]["steps"] for d in docs):
    sys.exit("long_budget.py: the ablation JSON files were run with different steps")
shipped = xeon_ablation()
arms = ("I", "III (=SSC)", "I (no fusion)", "I (GT boxes)")
recs = {a: by_seed(docs, a) for a in arms}
fig = {a: {s: scores_and_detection(r) for s, r in recs[a].items()} for a in arms}
seeds = sorted(recs["I"])
same_start = all(recs["I"][s]["start_sha256"] == recs["III (=SSC)"][s]["start_sha256"] for s in seeds)
out = {"seeds": seeds, "steps": docs[0]["steps"], "same_start_weights": same_start, "arms": {}, "differences": {},
       SHIPPED: {}}
for a in arms:
    for s in seeds:
        out["arms"][f"{a}, seed {s}"] = {k: round(v, 3) for k, v in fig[a][s].items()}
        out["arms"][f"{a}, seed {s}"]["train seconds"] = recs[a][s].get("train_seconds")
out["arm means"] = {a: summary([recs[a][s] for s in seeds], scores_and_detection) for a in arms}
pairs = (("I - III (=SSC)", "I", "III (=SSC)"), ("I - I (no fusion)", "I", "I (no fusion)"),
         ("I (no fusion) - III (=SSC)", "I (no fusion)", "III (=SSC)"), ("I (GT boxes) - I", "I (GT boxes)", "I"))
for name, a, b in pairs:                   # per-seed differences, their mean, std and verdict: the ablation's rule
    out["differences"][f"{name}, seeds {seeds[0]}-{seeds[-1]}"] = paired_by_seed(recs[a], recs[b], seeds,
                                                                               scores_and_detection)
    sa, sb = by_seed([shipped], a), by_seed([shipped], b)
    if sa and sb:
        out[SHIPPED][name] = paired_by_seed(sa, sb, sorted(sa), scores_and_detection)
print(json.dumps(out, indent=1))
