"""What the run-summary scripts of docs/chain (stage2_budget.py, det_reuse.py, total_budget.py)
share: records of an arm by seed, mean / sample std over seeds, paired differences by the
ablation's rule (``report_tables.paired_difference``), ``scores``, the figures that
total_budget.py and stage3_budget.py report (the others pick their own), ``detection``,
the detector's figures of a record that stage3_budget.py and stage3_choices.py compare, and
``scores_and_detection``, both together, which depth_link.py and bev_heights.py report;
``xeon_ablation``, the three-seed ablation these scripts compare with (the Xeon's, of the data
rule before round 15), which depth_link.py, long_budget.py and stage2_budget.py read."""
import json
import statistics as st
from pathlib import Path

from ocsop_lite.report_tables import paired_difference

XEON_ABLATION = Path(__file__).resolve().parents[2] / "docs" / "ablation" / "xeon_before_round15" / "ablation.json"


def xeon_ablation() -> dict:
    """docs/ablation/xeon_before_round15/ablation.json, the ablation shipped until round 18."""
    with open(XEON_ABLATION) as f:
        return json.load(f)


def scores(r) -> dict:
    """Lite and official mIoU / mIoU_obj / mIoU_bg, official IoU and car IoU, depth AbsRel of a record."""
    off, lite = r["official"]["all"], r["lite"]["all"]
    return {"lite miou": lite["miou"], "lite miou_obj": lite["miou_obj"], "lite miou_bg": lite["miou_bg"],
            "official iou": off["iou"], "official miou": off["miou"], "official miou_obj": off["miou_obj"],
            "official miou_bg": off["miou_bg"], "official car": off["per_class"]["car"],
            "depth absrel": r["depth"]["absrel"]}


def detection(r, when) -> dict | None:
    """Candidate recall and Car BEV AP (loose) of a record's detection ``when`` ("after_stage2" /
    "after_stage3"), None where the record has none."""
    d = (r.get("detection") or {}).get(when)
    return None if d is None else {"candidate recall": d["candidate_recall"], "car bev ap loose": d["car_bev_ap_loose"]}


def scores_and_detection(r) -> dict:
    """``scores`` and, where the record has them, the ``detection`` figures after stages 2 and 3,
    named "<figure> <after_stage2 | after_stage3>"."""
    f = scores(r)
    for when in ("after_stage2", "after_stage3"):
        for k, v in (detection(r, when) or {}).items():
            f[f"{k} {when}"] = v
    return f


def by_seed(docs, arm) -> dict:
    """{seed: record} of ``arm`` over ablation JSON documents."""
    return {r["seed"]: r for d in docs for r in d["records"].get(arm, [])}


def mean_std(xs) -> dict:
    """Mean, sample std (None for one seed) and the per-seed values, rounded to 3 digits."""
    return {"mean": round(st.mean(xs), 3), "std": round(st.stdev(xs), 3) if len(xs) > 1 else None,
            "per_seed": [round(x, 3) for x in xs]}


def summary(records, figures) -> dict:
    """``mean_std`` of every figure of ``figures(record)`` over the records (one per seed)."""
    fs = [figures(r) for r in records]
    return {k: mean_std([f[k] for f in fs]) for k in fs[0]}


def paired(a, b, figures) -> dict:
    """Per-seed differences a - b of every figure both records have (lists of records, one per seed)."""
    fa, fb = [figures(x) for x in a], [figures(y) for y in b]
    return {k: paired_difference([x[k] for x in fa], [y[k] for y in fb]) for k in fa[0] if k in fb[0]}


def paired_by_seed(a, b, seeds, figures) -> dict:
    """``paired`` of two {seed: record} maps (``by_seed``) over ``seeds``."""
    return paired([a[s] for s in seeds], [b[s] for s in seeds], figures)
