"""The demo's and the ablation's reports: tables laid out like the paper's, figures, verdicts.

``ablation_markdown(doc)`` turns the ablation's JSON document (experiments.ablation_json)
into ``table2.md``; ``write_report`` writes the demo's ``report.md``. Both say which grid
every table is on (the lite preset's grid, labels downsampled; the official 256 x 256 x 32
grid, predict -> evaluate), set the paper's numbers beside the official ones only, say
whether the paper's order holds against the spread over seeds, and lay out the chain link
by link (depth, detection after stage 2 and 3, fusion on / off / ground-truth boxes).

Figures (PNG, written atomically next to ``report.md``):
  * ``per_class_iou.png``: per-class IoU bars of the arms (the paper's question: does
    object-centric awareness raise the foreground classes without hurting the rest?);
  * ``bev_val.png``: BEV of ground truth, III and I on validation frames, FoV shaded;
  * ``scene_3d_{gt,...}.png``: pyvista renders, unknown voxels at 20 % opacity (the paper's Fig. 4);
  * ``detection_bev_I.png``: the heatmap with ground-truth and kept boxes of setting I;
  * ``loss_curves.png``: the loss terms of every phase.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .classes import BACKGROUND, CLASS_NAMES, FOREGROUND
from .io_utils import atomic_write_text


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def slug(name: str) -> str:
    """A file-name form of an arm's name: "III (=total)" -> "III_total", "I (no fusion)" -> "I_no_fusion"."""
    out = "".join(c if c.isalnum() else "_" for c in str(name))
    while "__" in out:
        out = out.replace("__", "_")
    return out.strip("_")


def per_class_bars(results: dict, path, grid: str | None = None) -> None:
    """Grouped bars of per-class IoU, one group per class, one bar per setting / arm."""
    from .viz import save_figure

    plt = _plt()
    order = [CLASS_NAMES[c] for c in FOREGROUND + BACKGROUND]
    names = list(results)
    fig, ax = plt.subplots(figsize=(11, 3.6))
    w = 0.8 / max(1, len(names))
    for i, n in enumerate(names):
        vals = [results[n]["per_class"].get(c) for c in order]
        vals = [0.0 if v is None or (isinstance(v, float) and np.isnan(v)) else v for v in vals]
        ax.bar(np.arange(len(order)) + (i - (len(names) - 1) / 2) * w, vals, width=w, label=str(n))
    ax.axvline(len(FOREGROUND) - 0.5, color="k", lw=0.8, ls="--")
    ax.set_xticks(np.arange(len(order)), order, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("IoU (%)")
    ax.set_title("per-class IoU on the validation split (objects left of the dashed line)"
                 + (f", {grid}" if grid else ""))
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def loss_curves(histories: dict, path) -> None:
    """histories: {label: [{"step": .., "total": .., term: ..}, ...]} -> one panel per label."""
    from .viz import save_figure

    plt = _plt()
    labels = [k for k, v in histories.items() if v]
    fig, axes = plt.subplots(1, max(1, len(labels)), figsize=(4 * max(1, len(labels)), 3), squeeze=False)
    for ax, lab in zip(axes[0], labels):
        hist = histories[lab]
        keys = [k for k in hist[0] if k != "step"]
        steps = np.array([h["step"] for h in hist])
        for k in keys:
            v = np.array([h[k] for h in hist], dtype=np.float64)
            if len(v) >= 10:   # running mean over 10 steps for readability
                v = np.convolve(v, np.ones(10) / 10, mode="valid")
                s = steps[9:]
            else:
                s = steps
            ax.plot(s, v, label=k, lw=1.2 if k == "total" else 0.8)
        ax.set_title(lab, fontsize=9)
        ax.set_xlabel("step")
        ax.set_yscale("log")
        ax.legend(fontsize=6)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


@torch.no_grad()
def qualitative(models: dict, dataset, collate, cfg, out_dir, n_frames: int = 2, device="cpu") -> list[str]:
    """BEV rows (GT | each model) for the first ``n_frames`` frames, 3D renders of the first one,
    and the detection BEV of the models that detect. Returns the written file names."""
    from .inference import predict_batch
    from .runtime import move_batch
    from .viz import bev_labels, render_voxels_3d, save_figure

    plt = _plt()
    out_dir = Path(out_dir)
    written = []
    n = min(n_frames, len(dataset))
    cols = 1 + len(models)
    fig, axes = plt.subplots(n, cols, figsize=(3.3 * cols, 3.3 * n), squeeze=False)
    first = None
    for i in range(n):
        batch = move_batch(collate([dataset[i]]), torch.device(device))
        gt = batch["target"][0].cpu().numpy()
        fov = batch["fov_mask_out"][0].cpu().numpy()
        bev_labels(gt, fov_mask=fov, ax=axes[i, 0], voxel_size=cfg.grid.voxel_size,
                   title=f"ground truth {batch['meta'][0]['sequence']}/{batch['meta'][0]['frame']}")
        preds = {}
        for j, (name, model) in enumerate(models.items()):
            out = predict_batch(model, batch)
            pred = out["pred"][0].cpu().numpy()
            preds[name] = (pred, out)
            shown = np.where(gt == 255, 255, pred)        # unknown stays unknown, as in the paper's figures
            bev_labels(shown, fov_mask=fov, ax=axes[i, j + 1], voxel_size=cfg.grid.voxel_size, title=str(name))
        if first is None:
            first = (batch, gt, fov, preds)
    for ax in axes.ravel():
        ax.tick_params(labelsize=6)
    fig.tight_layout()
    save_figure(fig, out_dir / "bev_val.png")
    plt.close(fig)
    written.append("bev_val.png")

    batch, gt, fov, preds = first
    invalid = gt == 255
    render_voxels_3d(gt, out_dir / "scene_3d_gt.png", voxel_size=cfg.grid.voxel_size, fov_mask=fov, invalid=invalid)
    written.append("scene_3d_gt.png")
    for name, (pred, out) in preds.items():
        render_voxels_3d(np.where(invalid, 255, pred), out_dir / f"scene_3d_{slug(name)}.png",
                         voxel_size=cfg.grid.voxel_size, fov_mask=fov, invalid=invalid)
        written.append(f"scene_3d_{slug(name)}.png")
    for name, (pred, out) in preds.items():
        if "det" not in out:
            continue
        written.append(detection_bev(out, batch, cfg, out_dir / f"detection_bev_{slug(name)}.png", title=str(name)))
    return written


def _box_outline(box):
    from .geometry import box_corners

    c = box_corners(np.asarray(box, dtype=np.float64)[None])[0, :4, :2]
    return np.vstack([c, c[:1]])


def detection_bev(out: dict, batch: dict, cfg, path, title: str = "") -> str:
    """Heatmap (sigmoid) in BEV with ground-truth boxes (green) and kept boxes (red)."""
    from .viz import save_figure

    plt = _plt()
    heat = torch.sigmoid(out["det"]["heatmap"][0, 0]).cpu().numpy()        # (X', Y')
    o = cfg.grid.origin
    ext = (o[1] + heat.shape[1] * cfg.grid.lift_voxel_size, o[1], o[0], o[0] + heat.shape[0] * cfg.grid.lift_voxel_size)
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.imshow(heat[::-1, ::-1], extent=ext, cmap="viridis", vmin=0, vmax=1, interpolation="nearest")
    for b in batch["boxes"][0].cpu().numpy():
        c = _box_outline(b)
        ax.plot(c[:, 1], c[:, 0], color="lime", lw=1.2)
    if "boxes" in out:
        for b, s in zip(out["boxes"][0].cpu().numpy(), out["scores"][0].cpu().numpy()):
            c = _box_outline(b)
            ax.plot(c[:, 1], c[:, 0], color="red", lw=1.0)
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_title(f"{title}: heatmap, GT boxes (green), kept boxes (red)", fontsize=8)
    ax.set_xlabel("y (m, left +)")
    ax.set_ylabel("x (m, forward)")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return Path(path).name


def _fmt(v):
    return "-" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.2f}"


# --------------------------------------------------------------------------- shared sections
PAPER_COLUMNS = {"I (paper)": "I", "II (paper)": "II", "III (paper)": "III", "IV (paper)": "IV"}


def grid_names(doc: dict) -> tuple[str, str]:
    g = doc.get("lite_grid") or {}
    dims = "x".join(str(d) for d in g.get("dims", ())) or "preset"
    lite = f"lite grid {dims} ({g.get('voxel_size', float('nan')):.1f} m, labels downsampled)"
    return lite, "official grid 256x256x32 (0.2 m, predict -> evaluate)"


def grid_blocks(records: dict, grid: str, part: str = "all") -> dict:
    """{arm: [block per seed]} of one grid ("lite" / "official") from flat records; arms without it left out."""
    out = {}
    for arm, runs in records.items():
        blocks = [(r.get(grid) or {}).get(part) for r in runs]
        if runs and all(b is not None for b in blocks):
            out[arm] = blocks
    return out


def chain_rows(doc: dict) -> dict:
    """Rows of ``report_tables.table_chain`` from the flat records of the JSON document."""
    rows = {}
    if doc.get("stage1"):
        rows["stage 1 (shared start)"] = {"depth_absrel": [r.get("depth", {}).get("absrel") for r in doc["stage1"]]}
    for arm, runs in doc["records"].items():
        row = {"depth_absrel": [r.get("depth", {}).get("absrel") for r in runs]} if arm not in DIAGNOSTIC_ARMS else {}
        if arm not in DIAGNOSTIC_ARMS:
            for st, tag in (("after_stage2", "s2"), ("after_stage3", "s3")):
                dets = [(r.get("detection") or {}).get(st) for r in runs]
                if any(d is not None for d in dets):
                    row[f"recall_{tag}"] = [d and d.get("candidate_recall") for d in dets]
                    row[f"car_ap_{tag}"] = [d and d.get("car_bev_ap_loose") for d in dets]
        for grid, tag in (("lite", "lite"), ("official", "official")):
            blocks = [(r.get(grid) or {}).get("all") for r in runs]
            if any(b is not None for b in blocks):
                row[f"car_{tag}"] = [b and b["per_class"].get("car") for b in blocks]
                row[f"obj_{tag}"] = [b and b.get("miou_obj") for b in blocks]
        rows[arm] = row
    return rows


DIAGNOSTIC_ARMS = ("I (no fusion)", "I (GT boxes)")


def paired_values(records: dict, grid: str) -> dict:
    """{arm: {"miou_obj" | "miou_bg" | "miou" | "car": per-seed list}} of one grid, every arm's
    list in the seed order of the records; arms without that grid left out."""
    out = {}
    for arm, blocks in grid_blocks(records, grid).items():
        order = sorted(range(len(blocks)), key=lambda i: records[arm][i].get("seed", i))
        bs = [blocks[i] for i in order]
        out[arm] = {"miou_obj": [b.get("miou_obj") for b in bs], "miou_bg": [b.get("miou_bg") for b in bs],
                    "miou": [b.get("miou") for b in bs], "car": [b["per_class"].get("car") for b in bs]}
    return out


def order_verdicts(doc: dict) -> tuple[list[str], dict]:
    """The paper's order on mIoU_obj at both grids, with III = III (=SSC) and III = III (=total)."""
    from .report_tables import order_verdict

    lite_name, off_name = grid_names(doc)
    lines, out = [], {}
    for grid, gname in (("official", off_name), ("lite", lite_name)):
        blocks = grid_blocks(doc["records"], grid)
        for third in ("III (=SSC)", "III (=total)"):
            order = tuple(a for a in ("I", "II", third, "IV") if a in blocks)     # the arms that ran
            if third not in order or len(order) < 2:
                continue
            vals = {a: [b.get("miou_obj") for b in blocks[a]] for a in order}
            text, res = order_verdict(vals, order, key="mIoU_obj")
            out[f"{grid}/{third}"] = res
            lines += [f"**{gname}, III = {third}.** " + text, ""]
    return lines, out


def report_sections(doc: dict) -> list[str]:
    """The tables every report holds: verdict, both grids side by side, Table II at the
    official grid with the paper beside it, Table II at the lite grid, the chain."""
    from .report_tables import PAPER_TABLE_II, table_ablation, table_chain, table_grids

    lite_name, off_name = grid_names(doc)
    recs = doc["records"]
    lite_all, off_all = grid_blocks(recs, "lite"), grid_blocks(recs, "official")
    lines = ["## The paper's order (I > II > III > IV on mIoU_obj, the arms that ran)", ""]
    verdict_lines, _ = order_verdicts(doc)
    lines += verdict_lines or ["Not enough arms to compare.", ""]
    from .report_tables import table_paired

    for grid, gname in (("official", off_name), ("lite", lite_name)):
        vals = paired_values(recs, grid)
        if vals:
            lines += [f"## Paired differences, {gname}", "", table_paired(vals, grid=gname), ""]
    lines += ["## Both grids side by side", "",
              table_grids(lite_all, off_all, lite_grid=lite_name, official_grid=off_name), ""]
    if off_all:
        with_paper = dict(off_all)
        with_paper.update({k: PAPER_TABLE_II[v] for k, v in PAPER_COLUMNS.items()})
        lines += [f"## Table II, {off_name}, beside the paper's numbers", "",
                  table_ablation(with_paper, grid=off_name + "; the paper's columns: its SemanticKITTI validation "
                                 "figures"), ""]
    if lite_all:
        lines += [f"## Table II, {lite_name}", "", table_ablation(lite_all, grid=lite_name), ""]
    lines += ["## The chain, link by link", "", table_chain(chain_rows(doc), lite_grid=lite_name,
                                                            official_grid=off_name), ""]
    return lines


def ablation_markdown(doc: dict) -> str:
    """``table2.md`` of the ablation from its JSON document (experiments.ablation_json)."""
    wall = doc.get("wall_seconds") or 0.0
    lines = [f"# Ablation (Table II form), {doc['preset']} preset, seeds {doc['seeds']}", "",
             f"Command: `{doc['command']}`; wall time {wall:.0f} s ({wall / 60:.1f} min)"
             + ("" if doc.get("complete", True) else " (incomplete: not every seed has run)") + ".",
             f"Training data: {doc['train_data']} ({doc['train_frames']}"
             f"{' frames' if isinstance(doc['train_frames'], int) else ''}); validation: "
             f"{doc['val_frames']} on-disk frames.", "",
             "Protocol (experiments.py): stage 1 once per seed (EDD + U-Net), every arm with an EDD branches from "
             "that checkpoint (byte-identical start, `start_sha256` in the JSON); IV trains its own stage 1 with the "
             f"same total budget. Steps: {json.dumps(doc['steps'])}.",
             f"Learning rate: {doc['lr_rule']}.",
             f"Our choices in stage 3: {json.dumps(doc['choices'])}.", ""]
    lines += report_sections(doc)
    return "\n".join(lines)


def arm_time_rows(records: dict) -> list[str]:
    """The report's table of what each arm trained: its phases (steps) and training seconds.
    An arm's ``train_seconds`` when it has one, else the sum of its phases' seconds (the shared
    stage 1's record has only its phase); evaluation-only arms (the diagnostics) train 0 s."""
    lines = ["| arm | phases (steps) | training time (s) |", "| --- | --- | ---: |"]
    for a, r in records.items():
        phases = r.get("phases", {})
        ph = ", ".join(f"{k} {v['steps']}" for k, v in phases.items()) or "evaluation only"
        secs = r.get("train_seconds", sum(v["seconds"] for v in phases.values()))
        lines.append(f"| {a} | {ph} | {secs:.0f} |")
    return lines


def write_report(out_dir, records: dict, cfg, *, data_info: dict, figures: list[str], timings: dict,
                 steps: dict | None = None) -> None:
    """``report.md`` of the demo: what ran, the verdict on the paper's claim, the tables of
    both grids, the chain and the figures. ``records``: ``experiments.run_seed``'s result."""
    from .detection_eval import format_table
    from .experiments import LR_RULE, flat_record

    out_dir = Path(out_dir)
    flat = {a: flat_record(r) for a, r in records.items()}
    doc = {"preset": cfg.preset, "lite_grid": {"dims": list(cfg.grid.dims), "voxel_size": cfg.grid.voxel_size},
           "stage1": [flat["stage1"]] if "stage1" in flat else [],
           "records": {a: [r] for a, r in flat.items() if a != "stage1"}}
    lite_name, off_name = grid_names(doc)
    lines = ["# OC-SOP demo report", ""]
    lines += [f"Preset `{cfg.preset}`: output grid {cfg.grid.dims} of {cfg.grid.voxel_size:.1f} m voxels, "
              f"input image {cfg.image.input_hw[1]}x{cfg.image.input_hw[0]}, seed {cfg.train.seed}.",
              f"Data: {data_info}.", "",
              "Protocol (experiments.py): stage 1 trained once; every arm branches from it. "
              f"Steps: {json.dumps({k: v for k, v in (steps or {}).items() if k in records}) or '-'}. "
              f"Learning rate: {LR_RULE}.", ""]
    lines += arm_time_rows(records)
    lines += ["", f"Timings (s): {json.dumps(timings)}", ""]
    if "I" in flat:
        lines += ["## The paper's claim on this data", ""]
        for grid, gname in (("official", off_name), ("lite", lite_name)):
            a = (flat["I"].get(grid) or {}).get("all")
            if grid == "lite":
                lines += ["", f"At the {lite_name} (what the model trains on; not comparable with the paper):", ""]
            for third in ("III (=SSC)", "III (=total)"):
                b = (flat.get(third, {}).get(grid) or {}).get("all")
                if a is None or b is None:
                    continue
                d_obj = (a["miou_obj"] or 0) - (b["miou_obj"] or 0)
                d_bg = (a["miou_bg"] or 0) - (b["miou_bg"] or 0)
                lines.append(f"- {gname}, {third} -> I: mIoU_obj {_fmt(b['miou_obj'])} -> {_fmt(a['miou_obj'])} "
                             f"({d_obj:+.2f}), mIoU_bg {_fmt(b['miou_bg'])} -> {_fmt(a['miou_bg'])} ({d_bg:+.2f}), "
                             f"IoU {_fmt(b['iou'])} -> {_fmt(a['iou'])}, mIoU {_fmt(b['miou'])} -> {_fmt(a['miou'])}.")
            if grid == "official" and a is not None:
                lines.append("- the paper (Table II, SemanticKITTI validation, 256 x 256 x 32): mIoU_obj 3.41 -> 7.95, "
                             "mIoU_bg 18.81 -> 19.83, IoU 41.52 -> 43.30, mIoU 12.33 -> 14.56 from setting III to I.")
        lines += ["", "One seed: the spread over seeds is not measured by the demo (`python -m ocsop_lite ablation "
                  "--seeds 3` measures it), so no difference here is a result; read it as an indication.", ""]
        for st in ("after_stage2", "after_stage3"):
            det = (records["I"].get("detection") or {}).get(st)
            if det:
                lines += [f"Detection of setting I's branch on the validation frames, {st.replace('_stage', ' stage ')} "
                          "(AP|R40 in percent, after NMS; the first thing to check when the fusion does not help):",
                          "", format_table(det), ""]
        det3 = (records["I"].get("detection") or {}).get("after_stage3")
        if det3:
            recall, loose = det3.get("candidate_recall"), det3["map"].get("bev@loose")
            if (recall is not None and recall < 0.5) or (loose is not None and loose < 10):
                lines += [f"The detection branch is weak here (candidate recall {recall:.2f}, BEV mAP at the loose "
                          f"thresholds {loose:.1f}): the boxes that reach the fusion are mostly not objects; compare "
                          "the rows I, I (no fusion) and I (GT boxes) of the chain below.", ""]
    lines += report_sections(doc)
    lines += ["## Figures", ""]
    for f in figures:
        lines.append(f"![{f}]({f})")
        lines.append("")
    atomic_write_text(out_dir / "report.md", "\n".join(lines))
