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

from runs import by_seed, scores_and_detection

ROOT = Path(__file__).resolve().parents[2]
doc = json.load(open(sys.argv[1]))
shipped = json.load(open(ROOT / "docs" / "ablation" / "ablation.json"))
arms = ("I", "III (=SSC)", "I (no fusion)", "I (GT boxes)")
recs = {a: by_seed([doc], a) for a in arms}
seeds = sorted(recs["I"])
same_start = all(recs["I"][s]["start_sha256"] == recs["III (=SSC)"][s]["start_sha256"] for s in seeds)
out = {"seeds": seeds, "steps": doc["steps"], "same_start_weights": same_start, "arms": {}, "differences": {},
       "shipped ablation, mean over seeds 0-2 (200 stage-3 steps, another machine)": {}}
for a in arms:
    for s in seeds:
        r = recs[a][s]
        out["arms"][f"{a}, seed {s}"] = {k: round(v, 3) for k, v in scores_and_detection(r).items()}
        out["arms"][f"{a}, seed {s}"]["train seconds"] = r.get("train_seconds")
for name, a, b in (("I - III (=SSC)", "I", "III (=SSC)"), ("I - I (no fusion)", "I", "I (no fusion)"),
                   ("I (GT boxes) - I", "I (GT boxes)", "I")):
    for s in seeds:
        fa, fb = scores_and_detection(recs[a][s]), scores_and_detection(recs[b][s])
        out["differences"][f"{name}, seed {s}"] = {k: round(fa[k] - fb[k], 3) for k in fa if k in fb}
    sa, sb = by_seed([shipped], a), by_seed([shipped], b)
    ds = [{k: scores_and_detection(sa[s])[k] - scores_and_detection(sb[s])[k]
           for k in scores_and_detection(sb[s]) if k in scores_and_detection(sa[s])} for s in sorted(sa)]
    out["shipped ablation, mean over seeds 0-2 (200 stage-3 steps, another machine)"][name] = {
        k: round(sum(d[k] for d in ds) / len(ds), 3) for k in ds[0]}
print(json.dumps(out, indent=1))
