"""Markdown tables laid out like the paper's Table I (per class) and Table II (ablation).

Table I (Sec. IV-B): one row per method; columns Method | IoU | mIoU | the 8 object classes
| the 11 background classes, each class header carrying its share of the occupied voxels
of the SemanticKITTI training split (e.g. "car (3.92%)"). The paper's object columns are
NOT in learning-id order (car, truck, bicycle, motorcycle, other-vehicle, person,
bicyclist, motorcyclist); we keep the paper's order so tables can be compared side by side.
The shares are computed from MonoScene's class counts (``classes.CLASS_FREQUENCIES``, the
non-empty classes only) and equal the paper's header to the printed two decimals.

Table II (Sec. IV-D): settings as columns (I-IV), rows: the three module flags (Dual
Decoder, Detection Branch, Deformable Cross-attention), the per-class IoUs (objects, then
background), IoU and mIoU. We add mIoU_obj and mIoU_bg rows (the paper quotes them in the
text only) and, when a setting holds several runs (seeds), print mean +- sample std
(ddof = 1), which the paper does not report.

Every table names its grid (``grid=``): the lite preset's output grid (128 x 128 x 16 of
0.4 m, against labels downsampled by the majority rule) and the official 256 x 256 x 32
grid (predict -> evaluate, as a submission) give very different numbers for the same
model; the paper's columns belong beside the official ones only.

``order_verdict`` says whether the paper's order (I > II > III > IV on mIoU_obj) holds,
step by step, against the spread over seeds; ``table_chain`` lays out the link-by-link
diagnostics (depth, detection after stage 2 and 3, fusion on / off / ground-truth boxes);
``table_grids`` the headline scores of both grids side by side.

Markdown has no multi-row headers, so the paper's "Objects" / "Background" spans become a
first column of row groups in Table II and a line under Table I. Missing scores (NaN or
None: a class absent from both prediction and ground truth) print as "-". Inputs are the
metric dicts of ``ocsop_lite.evaluation`` (percent), either a block with ``iou``/
``per_class`` or a full result with an ``"all"`` (and ``"fov"``) block; ``fov=True``
picks the FoV block.
"""
from __future__ import annotations

import math

import numpy as np

from .classes import CLASS_FREQUENCIES, CLASS_NAMES

# The paper's column order (Table I and II).
OBJECT_ORDER = ("car", "truck", "bicycle", "motorcycle", "other-vehicle", "person", "bicyclist", "motorcyclist")
BACKGROUND_ORDER = ("road", "parking", "sidewalk", "other-ground", "building", "fence", "vegetation",
                    "trunk", "terrain", "pole", "traffic-sign")
_OCC = CLASS_FREQUENCIES[1:] / CLASS_FREQUENCIES[1:].sum()
CLASS_SHARE_PERCENT = {name: 100.0 * float(f) for name, f in zip(CLASS_NAMES[1:], _OCC)}

# Which modules each ablation setting has (Table II): dual decoder, detection branch, deformable attention.
SETTING_FLAGS = {"I": (True, True, True), "II": (True, True, False), "III": (True, False, False),
                 "IV": (False, False, False),
                 # the protocol's arms (experiments.py): both III budgets are setting III; the
                 # bypass diagnostic has the branch trained but the attention switched off
                 "III (=SSC)": (True, False, False), "III (=total)": (True, False, False),
                 "I (no fusion)": (True, True, False), "I (GT boxes)": (True, True, True)}
FLAG_NAMES = ("Dual Decoder", "Detection Branch", "Deformable Cross-attention")

# The paper's Table II as printed (validation set, percent), for side-by-side reports.
# Note: the printed mIoU of setting I (14.56) is not the mean of its printed per-class
# values (14.83, which is Table I's test-set mIoU; the per-class rows of I equal Table I's).
_T2 = {
    "I":   [30.40, 4.80, 7.80, 6.30, 3.50, 5.80, 3.70, 1.30,
            56.00, 27.10, 29.50, 7.10, 21.50, 13.30, 20.80, 8.30, 22.20, 5.90, 6.40, 43.30, 14.56],
    "II":  [25.60, 3.90, 5.30, 4.20, 3.40, 4.40, 3.10, 1.20,
            55.80, 26.50, 29.10, 6.90, 19.90, 12.90, 20.50, 8.50, 21.50, 5.50, 6.10, 41.98, 13.92],
    "III": [17.80, 3.10, 0.40, 0.70, 2.50, 1.50, 1.10, 0.20,
            55.30, 27.70, 28.20, 7.30, 18.70, 10.90, 19.00, 6.30, 22.90, 4.80, 5.80, 41.52, 12.33],
    "IV":  [17.30, 0.70, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00,
            46.30, 12.10, 20.10, 4.20, 10.70, 6.90, 10.30, 1.30, 11.20, 0.30, 0.10, 29.78, 7.45],
}


def _paper_block(v):
    per = dict(zip(OBJECT_ORDER + BACKGROUND_ORDER, v[:19]))
    return {"iou": v[19], "miou": v[20], "per_class": per,
            "miou_obj": float(np.mean([per[c] for c in OBJECT_ORDER])),
            "miou_bg": float(np.mean([per[c] for c in BACKGROUND_ORDER])),
            "precision": float("nan"), "recall": float("nan")}


PAPER_TABLE_II = {k: _paper_block(v) for k, v in _T2.items()}


def _block(m: dict, fov: bool = False) -> dict:
    if "per_class" in m:
        return m
    key = "fov" if fov else "all"
    if key not in m or m[key] is None:
        raise ValueError(f"metrics hold no {key!r} block (keys: {sorted(m)})")
    return m[key]


def _isnan(v) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def fmt(v, digits: int = 2) -> str:
    return "-" if _isnan(v) else f"{float(v):.{digits}f}"


def _row(cells) -> str:
    return "| " + " | ".join(cells) + " |"


def table_per_class(results: dict, *, fov: bool = False, digits: int = 2, shares: bool = True,
                    obj_bg: bool = False) -> str:
    """Table I: ``results`` maps a method name to its metrics; returns a markdown table.

    Columns: Method | IoU | mIoU | 8 object classes | 11 background classes
    (+ mIoU_obj | mIoU_bg with ``obj_bg=True``); class headers carry the class share.
    """
    classes_ = OBJECT_ORDER + BACKGROUND_ORDER
    head = ["Method", "IoU", "mIoU"] + [f"{c} ({CLASS_SHARE_PERCENT[c]:.2f}%)" if shares else c for c in classes_]
    if obj_bg:
        head += ["mIoU_obj", "mIoU_bg"]
    lines = [_row(head), _row(["---"] + ["---:"] * (len(head) - 1))]
    for name, m in results.items():
        b = _block(m, fov)
        cells = [str(name), fmt(b["iou"], digits), fmt(b["miou"], digits)]
        cells += [fmt(b["per_class"].get(c), digits) for c in classes_]
        if obj_bg:
            cells += [fmt(b["miou_obj"], digits), fmt(b["miou_bg"], digits)]
        lines.append(_row(cells))
    lines.append("")
    lines.append(f"Objects: {', '.join(OBJECT_ORDER)}; background: {', '.join(BACKGROUND_ORDER)}. "
                 "IoU: occupancy only; mIoU: mean of the class IoUs, '-' (a class in neither ground truth nor prediction) "
                 "left out (percent"
                 + (", voxels in the camera FoV" if fov else "") + ").")
    return "\n".join(lines) + "\n"


def _cell(values, digits: int) -> str:
    v = np.array([np.nan if _isnan(x) else float(x) for x in values], dtype=np.float64)
    v = v[~np.isnan(v)]
    if v.size == 0:
        return "-"
    if len(values) == 1:
        return f"{v[0]:.{digits}f}"
    std = float(v.std(ddof=1)) if v.size > 1 else 0.0
    return f"{v.mean():.{digits}f} ± {std:.{digits}f}"


def table_ablation(results: dict, *, fov: bool = False, digits: int = 2, flags: dict | None = None,
                   grid: str | None = None) -> str:
    """Table II: ``results`` maps a setting ("I".."IV", or any name) to its metrics or to a
    list of metrics over seeds (printed as mean ± std). Settings are the columns.

    Module flags come from ``flags[name]`` = (dual decoder, detection, deformable), else
    ``SETTING_FLAGS[name]``, else ``SETTING_FLAGS`` of the name's first word (e.g. "I (paper)").
    ``grid``: named in the table's note (e.g. "official 256x256x32").
    """
    names = list(results)
    runs = {n: [_block(m, fov) for m in (results[n] if isinstance(results[n], (list, tuple)) else [results[n]])]
            for n in names}
    for n in names:
        if not runs[n]:
            raise ValueError(f"setting {n!r} has an empty list of runs")
    head = ["", "Setting"] + [str(n) for n in names]
    lines = [_row(head), _row(["---", "---"] + [":---:"] * len(names))]

    def flag_of(n):
        if flags and n in flags:
            return flags[n]
        if n in SETTING_FLAGS:
            return SETTING_FLAGS[n]
        return SETTING_FLAGS.get(str(n).split()[0] if str(n).split() else "", None)

    for i, fname in enumerate(FLAG_NAMES):
        cells = []
        for n in names:
            f = flag_of(n)
            cells.append("?" if f is None else ("✓" if f[i] else "-"))
        lines.append(_row(["", fname] + cells))
    for group, order in (("Objects", OBJECT_ORDER), ("Background", BACKGROUND_ORDER)):
        for j, c in enumerate(order):
            cells = [_cell([r["per_class"].get(c) for r in runs[n]], digits) for n in names]
            lines.append(_row([f"**{group}**" if j == 0 else "", c] + cells))
    for key, label in (("iou", "IoU"), ("miou", "mIoU"), ("miou_obj", "mIoU_obj"), ("miou_bg", "mIoU_bg")):
        lines.append(_row(["", label] + [_cell([r.get(key) for r in runs[n]], digits) for n in names]))
    n_runs = {len(runs[n]) for n in names}
    note = "" if n_runs == {1} else " Cells with several runs: mean ± sample std over seeds."
    lines.append("")
    lines.append((f"Grid: {grid}. " if grid else "") + "Percent" + (", voxels in the camera FoV" if fov else "")
                 + "." + note)
    return "\n".join(lines) + "\n"


def _values(runs, key):
    return [None if r is None else r.get(key) for r in runs]


def _stats(values) -> tuple[float, float, int]:
    """(mean, sample std (NaN for one value), n) of the non-missing values."""
    v = np.array([np.nan if _isnan(x) else float(x) for x in values], dtype=np.float64)
    v = v[~np.isnan(v)]
    if v.size == 0:
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else float("nan"), int(v.size)


def table_grids(lite: dict, official: dict, *, keys=("iou", "miou", "miou_obj", "miou_bg"), digits: int = 2,
                lite_grid: str = "lite", official_grid: str = "official 256x256x32") -> str:
    """Headline scores of both grids side by side: rows = arms, columns = each key at the lite
    grid then at the official grid. ``lite`` / ``official``: {arm: block or list of blocks over
    seeds} (a block: ``iou``, ``miou``, ...; None = not measured)."""
    label = {"iou": "IoU", "miou": "mIoU", "miou_obj": "mIoU_obj", "miou_bg": "mIoU_bg", "precision": "Precision",
             "recall": "Recall"}
    head = ["arm"] + [f"{label.get(k, k)} (lite)" for k in keys] + [f"{label.get(k, k)} (official)" for k in keys]
    lines = [_row(head), _row(["---"] + ["---:"] * (len(head) - 1))]
    for arm in dict.fromkeys(list(lite) + list(official)):
        cells = [str(arm)]
        for src in (lite, official):
            runs = src.get(arm)
            runs = runs if isinstance(runs, (list, tuple)) else [runs]
            for k in keys:
                cells.append(_cell(_values(runs, k), digits) if any(r is not None for r in runs) else "-")
        lines.append(_row(cells))
    lines.append("")
    lines.append(f"Percent, whole volume. lite = {lite_grid}: the preset's output grid against labels downsampled by "
                 f"the majority rule; official = {official_grid}: the prediction tree scored by `evaluate` against "
                 "the full-resolution labels, as a submission is. Several runs: mean ± sample std over seeds.")
    return "\n".join(lines) + "\n"


PAPER_ORDER = ("I", "II", "III", "IV")


def order_verdict(values: dict, order=PAPER_ORDER, *, key: str = "mIoU_obj", digits: int = 2) -> tuple[str, dict]:
    """Does ``order[0] > order[1] > ...`` hold, and by how much against the spread?

    ``values``: {arm: list of per-seed scores (same seed order in every list)}. For each
    consecutive pair (a, b): the difference of the means and the spread, the larger of the
    two arms' sample std over seeds (what the table's ± shows). A step holds when a's mean
    is above b's by more than the spread; a smaller difference is not a result, whatever its
    sign; with one seed there is no spread and no step is a result. Returns (a sentence per
    step and an overall line, as Markdown; the numbers as a dict)."""
    steps, lines, all_hold = [], [], True
    for a, b in zip(order, order[1:]):
        ma, sa, na = _stats(values.get(a, []))
        mb, sb, nb = _stats(values.get(b, []))
        if na == 0 or nb == 0:
            steps.append({"pair": [a, b], "status": "not measured"})
            lines.append(f"- {a} vs {b}: not measured.")
            all_hold = False
            continue
        diff = ma - mb
        spread = float(np.nanmax([sa, sb])) if not (math.isnan(sa) and math.isnan(sb)) else float("nan")
        if math.isnan(spread):
            status = "one seed: no spread, not a result"
        elif abs(diff) <= spread:
            status = "smaller than the spread: not a result"
        elif diff > 0:
            status = "holds"
        else:
            status = "reversed"
        all_hold &= status == "holds"
        steps.append({"pair": [a, b], "mean_a": ma, "mean_b": mb, "difference": diff, "spread": spread,
                      "n_seeds": min(na, nb), "status": status})
        sp = "no spread (one seed)" if math.isnan(spread) else f"spread {spread:.{digits}f}"
        lines.append(f"- {a} {'>' if diff > 0 else '<=' if diff < 0 else '='} {b}: {key} {ma:.{digits}f} vs "
                     f"{mb:.{digits}f}, difference {diff:+.{digits}f}, {sp}: **{status}**.")
    order_s = " > ".join(order)
    head = (f"The paper's order {order_s} on {key} **holds** here: every step is larger than the spread over seeds."
            if all_hold else f"The paper's order {order_s} on {key} **does not hold** here as a result "
                             "(a step smaller than the spread, reversed, or measured on one seed):")
    return "\n".join([head, ""] + lines) + "\n", {"order": list(order), "key": key, "holds": all_hold,
                                                    "steps": steps}


PAIRS = (("I", "III (=SSC)", "the object branch at equal SSC steps"),
         ("I", "I (no fusion)", "the fusion, on the same trained model"),
         ("I", "II", "deformable attention against concatenation"),
         ("I (GT boxes)", "I", "what perfect boxes would add"),
         ("III (=total)", "I", "I's detection steps spent on SSC instead"),
         ("IV", "III (=total)", "external depth against the learned one, equal budget"))


def paired_difference(a: list, b: list) -> dict:
    """Per-seed differences a[s] - b[s] of two arms that share each seed's stage 1: their mean,
    sample std and a verdict. The differences, not the arms, carry the seed's noise once:
    a difference holds when its mean exceeds its own std over seeds and every seed has the
    same sign; with one seed there is no spread and nothing is a result."""
    pairs = [(float(x), float(y)) for x, y in zip(a, b) if not (_isnan(x) or _isnan(y))]
    d = np.array([x - y for x, y in pairs], dtype=np.float64)
    if d.size == 0:
        return {"n_seeds": 0, "status": "not measured"}
    mean = float(d.mean())
    std = float(d.std(ddof=1)) if d.size > 1 else float("nan")
    if math.isnan(std):
        status = "one seed: no spread, not a result"
    elif abs(mean) > std and (np.all(d > 0) or np.all(d < 0)):
        status = "a result" + (" (positive)" if mean > 0 else " (negative)")
    else:
        status = "smaller than its spread: not a result"
    return {"n_seeds": int(d.size), "per_seed": d.tolist(), "mean": mean, "std": std, "status": status}


def table_paired(values: dict, *, pairs=PAIRS, keys=("miou_obj", "miou_bg", "miou", "car"), digits: int = 2,
                 grid: str = "official") -> str:
    """Paired differences between arms (``paired_difference``), one row per pair that ran.
    ``values``: {arm: {key: per-seed list, in one seed order}}."""
    label = {"miou": "mIoU", "miou_obj": "mIoU_obj", "miou_bg": "mIoU_bg", "car": "car IoU"}
    head = ["a - b", "what it measures"] + [label.get(k, k) for k in keys]
    lines = [_row(head), _row(["---", "---"] + ["---:"] * len(keys))]
    for a, b, what in pairs:
        if a not in values or b not in values:
            continue
        cells = [f"{a} - {b}", what]
        for k in keys:
            r = paired_difference(values[a][k], values[b][k])
            if r["n_seeds"] == 0:
                cells.append("-")
                continue
            sd = "" if math.isnan(r["std"]) else f" ± {r['std']:.{digits}f}"
            mark = "**" if r["status"].startswith("a result") else ""
            cells.append(f"{mark}{r['mean']:+.{digits}f}{sd}{mark}")
        lines.append(_row(cells))
    lines.append("")
    lines.append(f"Grid: {grid}. Percent points, mean ± sample std over seeds of the per-seed difference (the arms of "
                 "a seed share its stage 1, its training scenes and its flips, so the seed's noise largely cancels). "
                 "Bold: a result (the mean exceeds its std and every seed has the same sign).")
    return "\n".join(lines) + "\n"


CHAIN_COLUMNS = (
    ("depth AbsRel", "depth_absrel", 3),
    ("cand. recall after st. 2", "recall_s2", 3),
    ("Car BEV AP (loose) after st. 2", "car_ap_s2", 1),
    ("cand. recall after st. 3", "recall_s3", 3),
    ("Car BEV AP (loose) after st. 3", "car_ap_s3", 1),
    ("car IoU (lite)", "car_lite", 2),
    ("mIoU_obj (lite)", "obj_lite", 2),
    ("car IoU (official)", "car_official", 2),
    ("mIoU_obj (official)", "obj_official", 2),
)


def table_chain(rows: dict, *, lite_grid: str = "lite", official_grid: str = "official 256x256x32") -> str:
    """The chain, link by link: ``rows`` = {row name: {column key: list of per-seed values}}
    (keys of ``CHAIN_COLUMNS``; a missing key prints "-"). Mean ± std over seeds."""
    head = ["arm"] + [c for c, _, _ in CHAIN_COLUMNS]
    lines = [_row(head), _row(["---"] + ["---:"] * len(CHAIN_COLUMNS))]
    for name, vals in rows.items():
        cells = [str(name)]
        for _, key, digits in CHAIN_COLUMNS:
            v = vals.get(key)
            cells.append(_cell(v, digits) if v else "-")
        lines.append(_row(cells))
    lines.append("")
    lines.append("Depth AbsRel: mean |d_hat - d| / d over the validation pixels with a depth in the bin range; for the "
                 "EDD arms the expected depth of the finest lifting scale against the min-pooled rendered depth, for "
                 "IV its external depth at the input size. Candidate recall: ground-truth centres within 1 m of a "
                 "top-K heatmap peak; Car BEV AP|R40 at IoU 0.5, after NMS; both from the model as it is after "
                 "stage 2 and after stage 3. Class IoUs in percent, whole volume, at the "
                 f"{lite_grid} and the {official_grid}. Fusion on / bypassed / fed ground-truth boxes: "
                 "rows I, I (no fusion), I (GT boxes).")
    return "\n".join(lines) + "\n"


def table_summary(result: dict, digits: int = 2) -> str:
    """A short table for one evaluation: rows "all voxels" / "camera FoV", columns the scores."""
    keys = ("iou", "precision", "recall", "miou", "miou_obj", "miou_bg")
    lines = [_row(["voxels", "IoU", "Precision", "Recall", "mIoU", "mIoU_obj", "mIoU_bg", "n"]),
             _row(["---"] + ["---:"] * 7)]
    for label, key in (("all", "all"), ("camera FoV", "fov")):
        b = result.get(key)
        if b is None:
            continue
        lines.append(_row([label] + [fmt(b[k], digits) for k in keys] + [str(b.get("n_voxels", ""))]))
    return "\n".join(lines) + "\n"
