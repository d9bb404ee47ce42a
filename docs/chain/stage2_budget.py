"""Summarise the detection-budget runs: setting I with 1500 stage-2 steps against the shipped
three-seed ablation (500), per seed and paired.  Prints one JSON object.

    python -m ocsop_lite ablation --data DATA --out RUN/seedS --seeds 1 --first-seed S --stream \\
        --threads 1 --arms I "III (=SSC)" "I (no fusion)" "I (GT boxes)" --set train.steps=200,1500,200
    python docs/chain/stage2_budget.py RUN/seed0/ablation.json RUN/seed1/ablation.json ...

The runs branch from the same stage 1 as the shipped ablation's seeds (checked: the start
weights' sha256 of every arm equals the shipped record's), so a per-seed difference changes
one thing, the number of stage-2 steps.  Paired differences follow the ablation's rule
(``report_tables.paired_difference``): a result when the mean exceeds its std and every seed
has the same sign."""
import json
import sys

from runs import by_seed, summary, xeon_ablation
from runs import paired as paired_figures

old = xeon_ablation()
new = [json.load(open(p)) for p in sys.argv[1:]]


def record(doc, arm, seed):
    return by_seed([doc], arm).get(seed)


def figures(r):
    lite, off = r["lite"]["all"], r["official"]["all"]
    f = {"lite miou": lite["miou"], "lite miou_obj": lite["miou_obj"], "lite miou_bg": lite["miou_bg"],
         "official iou": off["iou"], "official miou": off["miou"], "official miou_obj": off["miou_obj"],
         "official miou_bg": off["miou_bg"], "official car": off["per_class"]["car"]}
    det = r.get("detection") or {}
    for k in ("after_stage2", "after_stage3"):
        if det.get(k):
            f[f"recall {k}"] = det[k]["candidate_recall"]
            f[f"car bev ap loose {k}"] = det[k]["car_bev_ap_loose"]
    if r.get("depth"):
        f["depth absrel"] = r["depth"]["absrel"]
    return f


seeds = sorted({r["seed"] for d in new for r in d["records"]["I"]})
rec_new = {arm: by_seed(new, arm) for arm in new[0]["records"]}
same_start = all(rec_new[arm][s].get("start_sha256") == record(old, arm, s).get("start_sha256")
                 for arm in rec_new for s in seeds)
out = {"seeds": seeds, "steps_new": new[0]["steps"], "steps_shipped": old["steps"],
       "same_start_weights_as_the_shipped_ablation": same_start, "arms": {}, "paired": {}}
for arm in rec_new:
    out["arms"][f"{arm}, stage 2 1500"] = summary([rec_new[arm][s] for s in seeds], figures)
    out["arms"][f"{arm}, stage 2 500 (shipped ablation)"] = summary([record(old, arm, s) for s in seeds], figures)


def paired(name, a, b):
    """Per-seed differences of every figure the two arms share, by the ablation's own rule
    (``report_tables.paired_difference``: mean, sample std, per seed, verdict)."""
    out["paired"][name] = paired_figures(a, b, figures)


paired("I (1500) - I (500)", [rec_new["I"][s] for s in seeds], [record(old, "I", s) for s in seeds])
paired("I (1500) - III (=SSC)", [rec_new["I"][s] for s in seeds], [rec_new["III (=SSC)"][s] for s in seeds])
paired("I (500) - III (=SSC)", [record(old, "I", s) for s in seeds], [record(old, "III (=SSC)", s) for s in seeds])
paired("I (1500) - I (1500, no fusion)", [rec_new["I"][s] for s in seeds], [rec_new["I (no fusion)"][s] for s in seeds])
paired("I (1500, no fusion) - III (=SSC)", [rec_new["I (no fusion)"][s] for s in seeds],
       [rec_new["III (=SSC)"][s] for s in seeds])
paired("I (1500, GT boxes) - I (1500)", [rec_new["I (GT boxes)"][s] for s in seeds], [rec_new["I"][s] for s in seeds])
out["wall_seconds_per_seed"] = [d["wall_seconds"] for d in new]
print(json.dumps(out, indent=1))
