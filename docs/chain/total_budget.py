"""Section 6's missing arm: III (=total) at the 1500-stage-2-step budget, i.e. stage 1 continued
on the SSC loss for all of I's 1700 steps after stage 1, against I (1500) and III (=SSC) of the
same seeds.  Prints one JSON object.

    python -m ocsop_lite ablation --data DATA --out RUNT/seedS --seeds 1 --first-seed S --stream \\
        --threads 1 --resume --arms "III (=total)" --set train.steps=200,1500,200 --set train.num_workers=1
    python docs/chain/total_budget.py RUN/seed0/ablation.json ... -- RUNT/seed0/ablation.json ...

RUN: section 6's runs (I, III (=SSC), the diagnostics); RUNT/seedS resumes a copy of RUN/seedS's
finished stage 1 (the same weights: III (=total) starts from III (=SSC)'s start_sha256, checked).
One training thread in both, as every ablation run (the thread count does change the rounding:
6 steps at one and at two threads end up to 0.08 apart in a weight).  RUNT makes its stream in
one worker process (``train.num_workers=1``, the demo's way) instead of in-process, which
changes no batch: III (=SSC) of seed 0 made that way (RUNT/check_w1) scores exactly as RUN's
(``worker_check`` below).  Paired differences follow the ablation's rule
(``report_tables.paired_difference``).

    python docs/chain/total_budget.py RUN/seed*/ablation.json -- RUNT/seed*/ablation.json \\
        [--check RUNT/check_w1/ablation.json]"""
import json
import sys

from runs import by_seed, paired, scores, summary

args = sys.argv[1:]
check = None
if "--check" in args:
    i = args.index("--check")
    check = json.load(open(args[i + 1]))
    args = args[:i] + args[i + 2:]
cut = args.index("--")
base = [json.load(open(p)) for p in args[:cut]]
total = [json.load(open(p)) for p in args[cut + 1:]]


figures = scores


I, III, TOT = by_seed(base, "I"), by_seed(base, "III (=SSC)"), by_seed(total, "III (=total)")
seeds = sorted(TOT)
assert all(s in I for s in seeds)
# III (=total) and III (=SSC) both start as stage 1's setting-III model: the same start weights
same_start = all(TOT[s]["start_sha256"] == III[s]["start_sha256"] for s in seeds)
out = {"seeds": seeds, "steps": total[0]["steps"], "same_start_weights_as_III_SSC": same_start, "arms": {},
       "paired": {}}
for name, recs in (("I (1500)", I), ("III (=SSC)", III), ("III (=total), 1700 continuation steps", TOT)):
    out["arms"][name] = summary([recs[s] for s in seeds], figures)
    if name.startswith("III (=total)"):
        out["arms"][name]["train seconds"] = [recs[s]["train_seconds"] for s in seeds]
for name, a, b in (("I (1500) - III (=total)", I, TOT), ("III (=total) - III (=SSC)", TOT, III)):
    out["paired"][name] = paired([a[s] for s in seeds], [b[s] for s in seeds], figures)
if check is not None:
    w = check["records"]["III (=SSC)"][0]
    out["worker_check"] = {"seed": w["seed"], "identical_to_in_process": figures(w) == figures(III[w["seed"]]),
                           "start_weights_identical": w["start_sha256"] == III[w["seed"]]["start_sha256"]}
print(json.dumps(out, indent=1))
