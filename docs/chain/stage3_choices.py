"""Our two stage-3 choices against the paper's literal stage 3, at the shipped budget (200 / 500 /
200): the detection terms keep flowing into the backbone (``loss.det_stage3`` = 1; the paper's
stage 3 trains the SSC terms only) and the fusion also sees jittered ground-truth boxes
(``fusion.gt_mix_prob`` = 0.5; the paper's fuses its predictions only).  Prints one JSON object.

    # for each seed S and VARIANT in det0 (loss.det_stage3=0), mix0 (fusion.gt_mix_prob=0) and
    # paper (both): copies of the shipped ablation's stage 1 and of I's stage 2 of seed S in
    # RUNV/VARIANT/seedS, then
    python -m ocsop_lite ablation --data DATA --out RUNV/VARIANT/seedS --seeds 1 --first-seed S \\
        --stream --threads 1 --resume --arms I --set train.steps=200,500,200 --set KEY=VALUE ...
    python docs/chain/stage3_choices.py docs/ablation/xeon_before_round15/ablation.json [BASE/seed*/ablation.json] -- RUNV

BASE: arms I and III (=SSC) of more seeds than the shipped ablation's (``ablation --arms I
"III (=SSC)" --set train.steps=200,500,200``); a variant is compared on the seeds it has
(mix0 on seeds 0-4, the others on 0-2).

Only I's stage 3 differs from the shipped arm I of the same seed: the same stage 2 checkpoint
(I's start weights and detection figures after stage 2 checked equal to the shipped ones), the
same streamed scenes.  The shipped stage-2 checkpoints are those of stage3_budget.py's runs,
whose stage 2 is the shipped one (checked there).  Paired differences follow the ablation's
rule (``report_tables.paired_difference``)."""
import json
import sys
from pathlib import Path

from runs import by_seed, detection, paired, scores, summary

args = sys.argv[1:]
cut = args.index("--")
base = [json.load(open(p)) for p in args[:cut]]
root = Path(args[cut + 1])
VARIANTS = {"det0": "detection terms off in stage 3 (loss.det_stage3=0)",
            "mix0": "no ground-truth boxes in the fusion (fusion.gt_mix_prob=0)",
            "paper": "the paper's literal stage 3: both off"}
runs = {v: [json.load(open(p)) for p in sorted((root / v).glob("seed*/ablation.json"))] for v in VARIANTS}


def figures(r):
    return {**scores(r), **{f"{k} after stage 3": x for k, x in detection(r, "after_stage3").items()}}


I, III = by_seed(base, "I"), by_seed(base, "III (=SSC)")
out = {"variants": VARIANTS, "seeds": {}, "arms": {}, "paired": {}, "checks": {}}
V = {}
for v in VARIANTS:
    V[v] = by_seed(runs[v], "I")
    s = sorted(V[v])
    assert all(x in I and x in III for x in s), (v, s)
    out["seeds"][v] = s
    rec0 = runs[v][0]["choices"]
    out["checks"][v] = {"choices": {k: rec0[k] for k in ("loss.det_stage3", "fusion.gt_mix_prob")},
                        "same_start_weights": all(V[v][x]["start_sha256"] == I[x]["start_sha256"] for x in s),
                        "same_after_stage2": all(detection(V[v][x], "after_stage2") == detection(I[x], "after_stage2")
                                                 for x in s)}
for s in sorted({tuple(x) for x in out["seeds"].values()}):
    tag = f"seeds {s[0]}-{s[-1]}"
    out["arms"][f"I (shipped: det_stage3 1, gt_mix_prob 0.5), {tag}"] = summary([I[x] for x in s], figures)
    out["arms"][f"III (=SSC), {tag}"] = summary([III[x] for x in s], scores)
    out["paired"][f"I (shipped) - III (=SSC), {tag}"] = paired([I[x] for x in s], [III[x] for x in s], scores)
for v in VARIANTS:
    s = out["seeds"][v]
    out["arms"][f"I, {v}"] = summary([V[v][x] for x in s], figures)
    out["paired"][f"I, {v} - I (shipped)"] = paired([V[v][x] for x in s], [I[x] for x in s], figures)
    out["paired"][f"I, {v} - III (=SSC)"] = paired([V[v][x] for x in s], [III[x] for x in s], scores)
print(json.dumps(out, indent=1))
