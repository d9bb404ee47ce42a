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
                 "IV": (False, False, False)}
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
                 "IoU: occupancy only; mIoU: mean of the 19 class IoUs (percent"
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


def table_ablation(results: dict, *, fov: bool = False, digits: int = 2, flags: dict | None = None) -> str:
    """Table II: ``results`` maps a setting ("I".."IV", or any name) to its metrics or to a
    list of metrics over seeds (printed as mean ± std). Settings are the columns.

    Module flags come from ``SETTING_FLAGS`` for a name whose first word is I-IV
    (e.g. "I (paper)"), or from ``flags[name]`` = (dual decoder, detection, deformable).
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
    lines.append("Percent" + (", voxels in the camera FoV" if fov else "") + "." + note)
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
