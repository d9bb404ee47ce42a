"""Summarise the depth-link runs: settings I and III (=SSC) with the lifting reading an
estimate-like external depth (``--set edd.lift_depth=estimate``) against the shipped three-seed
ablation, whose lifting reads the EDD's own depth; per seed and paired.  Prints one JSON object.

    python -m ocsop_lite ablation --data DATA --out RUN/seedS --seeds 1 --first-seed S --stream \\
        --threads 1 --arms I "III (=SSC)" "I (no fusion)" "I (GT boxes)" --set edd.lift_depth=estimate
    python docs/chain/depth_link.py RUN/seed0/ablation.json RUN/seed1/ablation.json ...

Per seed one thing changes against the shipped ablation: the depth distribution the lifting
reads (same initial weights, checked: stage 1's init sha256 equals the shipped record's; the
same streamed scenes, validation frames, steps and learning-rate rule).  The estimate is
setting IV's error model on the rendered depth (``lifting.noisy_depth``, AbsRel about 0.1).
"depth absrel" of an estimate run is still the EDD's own expected depth, trained by the depth
loss but not read by the lifting.  Paired differences follow the ablation's rule
(``report_tables.paired_difference``)."""
import json
import sys
from pathlib import Path

from runs import by_seed, detection, scores, summary
from runs import paired as paired_figures

ROOT = Path(__file__).resolve().parents[2]
old = json.load(open(ROOT / "docs" / "ablation" / "ablation.json"))
new = [json.load(open(p)) for p in sys.argv[1:]]



def figures(r):
    """``runs.scores`` and, where the record has them, the detector's figures after stages 2 and 3."""
    f = scores(r)
    for when in ("after_stage2", "after_stage3"):
        for k, v in (detection(r, when) or {}).items():
            f[f"{k} {when}"] = v
    return f


seeds = sorted({r["seed"] for d in new for r in d["records"]["I"]})
rec_new = {arm: by_seed(new, arm) for arm in new[0]["records"]}
rec_old = {arm: by_seed([old], arm) for arm in rec_new}
init_old = {r["seed"]: r["init_sha256"] for r in old["stage1"]}
init_new = {r["seed"]: r["init_sha256"] for d in new for r in d["stage1"]}
out = {"seeds": seeds, "steps": new[0]["steps"], "choices_new": new[0]["choices"],
       "same_initial_weights_as_the_shipped_ablation": all(init_new[s] == init_old[s] for s in seeds),
       "arms": {}, "paired": {}}
for arm in rec_new:
    out["arms"][f"{arm}, lifting along the estimate"] = summary([rec_new[arm][s] for s in seeds], figures)
    out["arms"][f"{arm}, lifting along the EDD (shipped ablation)"] = summary([rec_old[arm][s] for s in seeds], figures)


def paired(name, a, b):
    out["paired"][name] = paired_figures([a[s] for s in seeds], [b[s] for s in seeds], figures)


for arm in rec_new:
    paired(f"{arm}: estimate - EDD", rec_new[arm], rec_old[arm])
paired("estimate: I - III (=SSC)", rec_new["I"], rec_new["III (=SSC)"])
paired("EDD: I - III (=SSC)", rec_old["I"], rec_old["III (=SSC)"])
paired("estimate: I - I (no fusion)", rec_new["I"], rec_new["I (no fusion)"])
paired("estimate: I (GT boxes) - I", rec_new["I (GT boxes)"], rec_new["I"])
out["wall_seconds_per_seed"] = [d["wall_seconds"] for d in new]
print(json.dumps(out, indent=1))
