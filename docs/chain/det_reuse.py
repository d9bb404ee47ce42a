"""Summarise the detection-stream reuse runs: setting I with 1500 stage-2 steps whose detection
stream uses each scene 4 times (``train.det_stream_reuse=4``) against the same runs with the
preset's 2 (section 6's runs).  Prints one JSON object.

    python -m ocsop_lite ablation --data DATA --out RUN4/seedS --seeds 1 --first-seed S --stream \\
        --threads 1 --resume --arms I "III (=SSC)" "I (no fusion)" "I (GT boxes)" \\
        --set train.steps=200,1500,200 --set train.det_stream_reuse=4
    python docs/chain/det_reuse.py RUN2/seed0/ablation.json ... -- RUN4/seed0/ablation.json ...

RUN4/seedS starts from copies of RUN2/seedS's finished stage-1 and III (=SSC) folders
(``--resume`` loads them: the SSC stream is the same, so they would be retrained byte for byte),
so a per-seed difference of I changes one thing, how often stage 2 sees a new scene (750 scenes
in 1500 steps against 375).  Paired differences follow the ablation's rule
(``report_tables.paired_difference``)."""
import json
import sys

from runs import by_seed as of
from runs import paired as paired_figures
from runs import summary

cut = sys.argv.index("--")
runs = {"reuse 2": [json.load(open(p)) for p in sys.argv[1:cut]],
        "reuse 4": [json.load(open(p)) for p in sys.argv[cut + 1:]]}


def figures(r):
    off = r["official"]["all"]
    f = {"lite miou": r["lite"]["all"]["miou"], "lite miou_obj": r["lite"]["all"]["miou_obj"],
         "official miou": off["miou"], "official miou_obj": off["miou_obj"], "official miou_bg": off["miou_bg"],
         "official car": off["per_class"]["car"]}
    for k, v in (r.get("detection") or {}).items():
        f[f"recall {k}"] = v["candidate_recall"]
        f[f"car bev ap loose {k}"] = v["car_bev_ap_loose"]
    if r.get("phases", {}).get("stage2"):
        f["stage-2 seconds"] = r["phases"]["stage2"]["seconds"]
    return f


seeds = sorted(of(runs["reuse 4"], "I"))
assert sorted(of(runs["reuse 2"], "I")) == seeds, "the two sets must hold the same seeds"
out = {"seeds": seeds, "steps": runs["reuse 4"][0]["steps"], "arms": {}, "paired": {}}
for name, docs in runs.items():
    for arm in ("I", "I (no fusion)", "I (GT boxes)", "III (=SSC)"):
        out["arms"][f"{arm}, det reuse {name[-1]}"] = summary([of(docs, arm)[s] for s in seeds], figures)
# III (=SSC) never reads the detection stream: the resumed copies must score as the originals
same_iii = all(figures(of(runs["reuse 2"], "III (=SSC)")[s]) == figures(of(runs["reuse 4"], "III (=SSC)")[s])
               for s in seeds)
out["III (=SSC) identical in both sets"] = same_iii


def paired(name, a, b):
    out["paired"][name] = paired_figures(a, b, figures)


I2, I4 = of(runs["reuse 2"], "I"), of(runs["reuse 4"], "I")
III = of(runs["reuse 4"], "III (=SSC)")
paired("I (reuse 4) - I (reuse 2)", [I4[s] for s in seeds], [I2[s] for s in seeds])
paired("I (reuse 4) - III (=SSC)", [I4[s] for s in seeds], [III[s] for s in seeds])
paired("I (reuse 2) - III (=SSC)", [I2[s] for s in seeds], [III[s] for s in seeds])
nf = of(runs["reuse 4"], "I (no fusion)")
paired("I (reuse 4) - I (reuse 4, no fusion)", [I4[s] for s in seeds], [nf[s] for s in seeds])
out["wall_seconds_per_seed"] = {k: [d["wall_seconds"] for d in v] for k, v in runs.items()}
print(json.dumps(out, indent=1))
