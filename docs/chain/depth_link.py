"""Summarise the depth-link runs: settings I and III (=SSC) with the lifting reading an
estimate-like external depth (``--set edd.lift_depth=estimate``) against the same protocol with
the lifting reading the EDD's own depth (the shipped preset), run on the same machine; per seed
and paired.  Also compares that EDD run with the shipped three-seed ablation, which was made on
another CPU.  Prints one JSON object.

    python -m ocsop_lite ablation --data DATA --out RUN/edd_seedS --seeds 1 --first-seed S --stream \
        --threads 1 --arms I "III (=SSC)" "I (no fusion)" "I (GT boxes)"
    python -m ocsop_lite ablation --data DATA --out RUN/est_seedS ... (the same) --set edd.lift_depth=estimate
    python docs/chain/depth_link.py RUN/edd_seed{0,1,2}/ablation.json -- RUN/est_seed{0,1,2}/ablation.json

Per seed one thing changes between the two runs: the depth distribution the lifting reads (same
initial weights, checked: stage 1's init sha256 equal; the same streamed scenes, validation
frames, steps, learning-rate rule and machine).  The estimate is setting IV's error model on the
rendered depth (``lifting.noisy_depth``, AbsRel about 0.1).  "depth absrel" of an estimate run
is still the EDD's own expected depth, trained by the depth loss but not read by the lifting.
Paired differences follow the ablation's rule (``report_tables.paired_difference``)."""
import json
import sys

from runs import by_seed, paired_by_seed, scores_and_detection, summary, xeon_ablation

shipped = xeon_ablation()
cut = sys.argv.index("--")
old = [json.load(open(p)) for p in sys.argv[1:cut]]          # the lifting along the EDD, this machine
new = [json.load(open(p)) for p in sys.argv[cut + 1:]]      # the lifting along the estimate



figures = scores_and_detection


seeds = sorted({r["seed"] for d in new for r in d["records"]["I"]})
rec_new = {arm: by_seed(new, arm) for arm in new[0]["records"]}
rec_old = {arm: by_seed(old, arm) for arm in rec_new}
rec_shipped = {arm: by_seed([shipped], arm) for arm in rec_new}
init = [{r["seed"]: r["init_sha256"] for d in docs for r in d["stage1"]} for docs in (old, new, [shipped])]
out = {"seeds": seeds, "steps": new[0]["steps"], "choices_new": new[0]["choices"],
       "same_initial_weights_in_all_three": all(init[0][s] == init[1][s] == init[2][s] for s in seeds),
       "arms": {}, "paired": {}, "edd_run_against_the_shipped_ablation": {}}
for arm in rec_new:
    out["arms"][f"{arm}, lifting along the estimate"] = summary([rec_new[arm][s] for s in seeds], figures)
    out["arms"][f"{arm}, lifting along the EDD"] = summary([rec_old[arm][s] for s in seeds], figures)
    out["arms"][f"{arm}, the shipped ablation (another CPU)"] = summary([rec_shipped[arm][s] for s in seeds], figures)
    same = [figures(rec_old[arm][s]) == figures(rec_shipped[arm][s]) for s in seeds]
    out["edd_run_against_the_shipped_ablation"][arm] = {"every figure equal, per seed": same}


def paired(name, a, b):
    out["paired"][name] = paired_by_seed(a, b, seeds, figures)


for arm in rec_new:
    paired(f"{arm}: estimate - EDD", rec_new[arm], rec_old[arm])
paired("estimate: I - III (=SSC)", rec_new["I"], rec_new["III (=SSC)"])
paired("EDD: I - III (=SSC)", rec_old["I"], rec_old["III (=SSC)"])
paired("estimate: I - I (no fusion)", rec_new["I"], rec_new["I (no fusion)"])
paired("estimate: I (GT boxes) - I", rec_new["I (GT boxes)"], rec_new["I"])
paired("EDD: I - I (no fusion)", rec_old["I"], rec_old["I (no fusion)"])
paired("I along the EDD: this machine - the shipped ablation (another CPU)", rec_old["I"], rec_shipped["I"])
out["wall_seconds_per_seed"] = {"estimate": [d["wall_seconds"] for d in new], "edd": [d["wall_seconds"] for d in old]}
print(json.dumps(out, indent=1))
