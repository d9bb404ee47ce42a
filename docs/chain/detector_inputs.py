"""Collect the detector-link runs of docs/chain.md sections 8 and 9 into one JSON: per input, the
runs' figures after 500 stage-2 steps and their mean / sample std over seeds.  Prints one JSON object.

    python docs/chain/detector_inputs.py "LABEL=run0.json,run1.json,run2.json" ... \
        "LABEL=ablation:RUN/edd_seed0/ablation.json,..."

A plain file is one ``oracle_detector.py`` / ``predicted_detector.py`` output; ``ablation:`` takes
setting I's detection after stage 2 from an ablation JSON (the head on F3D, trained with the
backbone as the protocol does)."""
import json
import sys

from runs import mean_std

FIGURES = ("candidate_recall", "car_bev_ap_loose", "bev_map_loose")


def load(path):
    if path.startswith("ablation:"):
        doc = json.load(open(path[len("ablation:"):]))
        r = doc["records"]["I"][0]
        return {"seed": r["seed"], "steps": doc["steps"]["I"]["stage2"], "after_stage2": r["detection"]["after_stage2"],
                "choices": doc.get("choices")}
    return json.load(open(path))


out = {"runs": {}, "summary": {}}
for arg in sys.argv[1:]:
    label, files = arg.rsplit("=", 1)            # labels may hold "=" ("III (=SSC)"), paths do not
    runs = [load(p) for p in files.split(",")]
    out["runs"][label] = runs
    out["summary"][label] = {k: mean_std([r["after_stage2"][k] for r in runs]) for k in FIGURES}
    out["summary"][label]["seeds"] = [r["seed"] for r in runs]
print(json.dumps(out, indent=1))
