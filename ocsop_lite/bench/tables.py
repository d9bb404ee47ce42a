"""The result as text: the targets and their verdicts, the CLI's summary, Markdown tables.
Reads only the result dict (``run_benchmark``'s JSON), so a stored JSON can be re-tabled.

    res["targets"] = target_verdicts(res)
    print("\\n".join(summary_lines(res)))
    open("bench.md", "w").write(markdown(res))
"""
from __future__ import annotations

from .workload import STAGES

# the targets of the issues (2 CPU cores, lite, batch 1), in ms unless noted: issue 8's first
# ones, then issue 13's sharper ones ("speed: twice the learning per CPU-second") and issue 12's
# streamed frame
TARGETS = {
    "forward_total_ms": 150.0,
    "train_step_total_ms": 500.0,
    "unet_fraction_of_conv3d_ceiling": 0.5,     # at least
    "full_forward_ms": 20000.0,
    "full_peak_mem_mb": 8192.0,
    "main_branch_forward_ms": 100.0,           # EDD + lifting + U-Net
    "main_branch_train_step_ms": 300.0,        # one step of training stage 1
    "object_branch_forward_ms": 30.0,          # detector + NMS + fusion, 20 boxes
    "rotated_iou_1000x1000_ms": 100.0,
    "deformable_attention_speedup": 50.0,      # at least, vs its loop reference
    "synthetic_frame_ms": 1000.0,              # one full-resolution synthetic frame
    "issue13_forward_total_ms": 40.0,
    "issue13_train_step_total_ms": 125.0,      # stage-3 step
    "issue13_full_forward_ms": 10000.0,
    "issue12_lite_frame_per_step": 1.0,        # a streamed lite frame costs at most one stage-3 step of the same run
}


def target_verdicts(res: dict) -> list:
    """[{name, target, unit, measured, met, missed_by_factor, missed_by}] for every target."""
    out = []

    def add(name, measured, target, higher_is_better=False, unit="ms"):
        if measured is None:
            out.append({"name": name, "target": target, "measured": None, "met": None, "note": "not measured"})
            return
        met = measured >= target if higher_is_better else measured <= target
        miss = 0.0 if met else (target / measured if higher_is_better else measured / target)
        out.append({"name": name, "target": target, "unit": unit, "measured": measured, "met": met,
                    "missed_by_factor": round(miss, 3) if not met else None,
                    "missed_by": (round(abs(measured - target), 3) if not met else None)})

    f, t = res["forward_ms"], res["train_step_ms"]
    add("whole forward, 20 boxes (ms)", f["total"], TARGETS["forward_total_ms"])
    add("full three-stage training step = stage-3 step (ms)", t["total"], TARGETS["train_step_total_ms"])
    add("3D U-Net fraction of the conv3d ceiling", res["ratios"]["unet_fraction_of_conv3d_ceiling"],
        TARGETS["unet_fraction_of_conv3d_ceiling"], higher_is_better=True, unit="ratio")
    full = res.get("full") or {}
    add("full preset forward on this device (ms)", full.get("forward_ms"), TARGETS["full_forward_ms"])
    add("full preset forward peak memory (MB)", full.get("peak_mb"), TARGETS["full_peak_mem_mb"], unit="MB")
    add("main branch forward, EDD + lifting + U-Net (ms)", f["edd"] + f["lifting"] + f["unet"], TARGETS["main_branch_forward_ms"])
    add("main branch training step = stage-1 step (ms)", res["train_stage_ms"]["stage1"], TARGETS["main_branch_train_step_ms"])
    add("detection head + NMS + fusion, 20 boxes (ms)", f["detector"] + f["nms"] + f["fusion"], TARGETS["object_branch_forward_ms"])
    iou1000 = [r["iou_ms"] for r in res["scaling"]["boxes"] if r["n"] == 1000 and r["layout"] == "street"]
    add("rotated IoU 1000 x 1000, street density (ms)", iou1000[0] if iou1000 else None, TARGETS["rotated_iou_1000x1000_ms"])
    add("vectorised deformable attention speed-up vs loop", res["ratios"]["speedup"].get("deformable_attention_vs_loop_reference"),
        TARGETS["deformable_attention_speedup"], higher_is_better=True, unit="x")
    add("one full-resolution synthetic frame (ms)", res.get("synthetic_frame_ms"), TARGETS["synthetic_frame_ms"])
    add("issue 13: whole forward, 20 boxes (ms)", f["total"], TARGETS["issue13_forward_total_ms"])
    add("issue 13: stage-3 training step (ms)", t["total"], TARGETS["issue13_train_step_total_ms"])
    add("issue 13: full preset forward (ms)", full.get("forward_ms"), TARGETS["issue13_full_forward_ms"])
    lite_frame = res.get("synthetic_frame_lite_ms")
    paired = (res.get("synthetic_frame_lite_vs_step") or {}).get("median_ratio")
    add("issue 12: streamed lite frame / stage-3 step" + (" (median of adjacent pairs)" if paired else ""),
        paired if paired else (lite_frame / t["total"] if lite_frame else None),
        TARGETS["issue12_lite_frame_per_step"], unit="ratio")
    return out


def summary_lines(res: dict) -> list[str]:
    """A readable summary of a result (the CLI prints it)."""
    f, t, g, r = res["forward_ms"], res["train_step_ms"], res["gflops"], res["ratios"]
    m = res["machine"]
    lines = [f"ocsop-lite bench: preset {res['preset']}, device {res['device']}, {res['threads']} threads, "
             f"load {res['load_before'][0]:.2f} -> {res['load_after'][0]:.2f}, {res['wall_s']:.0f} s",
             f"machine: {m['cpu']}; matmul {m['matmul_gflops']:.1f} GFLOP/s, conv3d {m['conv3d_gflops']:.1f} GFLOP/s, "
             f"copy {m['copy_gbs']:.1f} GB/s",
             f"{'stage':<10}{'fwd ms':>9}{'train ms':>10}{'GFLOP':>9}{'GFLOP/s':>9}{'x floor':>9}{'mem MB':>8}"]
    for k in (*STAGES, "total"):
        tf = r["to_floor"].get(k)
        lines.append(f"{k:<10}{f[k]:9.2f}{t.get(k, float('nan')):10.2f}{g['count'][k]:9.3f}{g['achieved'][k]:9.2f}"
                     f"{(tf if tf is not None else float('nan')):9.1f}{res['peak_mem_mb']['forward'][k]:8.1f}")
    ts = res["train_stage_ms"]
    lines.append(f"training stages: 1 {ts['stage1']:.1f} ms, 2 {ts['stage2']:.1f} ms, 3 {ts['stage3']:.1f} ms")
    lines += _branch_lines(res)
    lines.append("speed-ups: " + ", ".join(f"{k} {v:.1f}x" for k, v in r["speedup"].items()))
    lines.append("grid scales: " + ", ".join(f"{row['scale']}: {row['forward_ms']:.0f} ms" for row in res["scaling"]["grid"]))
    if res.get("full"):
        fu = res["full"]
        lines.append(f"full preset forward: {fu['forward_ms'] / 1e3:.1f} s, peak {fu['peak_mb']:.0f} MB"
                     + (f"; stage-3 training step {fu['train_step_stage3_ms'] / 1e3:.1f} s, peak "
                        f"{fu['train_step_stage3_peak_mb']:.0f} MB" if fu.get("train_step_stage3_ms") else ""))
    lines += floor_lines(res)
    for tg in res["targets"]:
        state = "n/a" if tg["met"] is None else ("met" if tg["met"] else f"MISSED x{tg['missed_by_factor']}")
        val = "-" if tg["measured"] is None else f"{tg['measured']:.3g}"
        lines.append(f"target {tg['name']}: {val} vs {tg['target']:g} -> {state}")
    lines += [f"note: {n}" for n in res["notes"]]
    return lines


def floor_lines(res: dict) -> list[str]:
    """The compute floor of the model's FLOPs at this run's conv3d ceiling (``compute_floor``)."""
    cf = res.get("compute_floor")
    if not cf:
        return []
    need = cf["ceiling_share_needed"]
    step = (f", stage-3 step {cf['stage3_step_gflop']:.2f} GFLOP -> {cf['stage3_step_ms']:.0f} ms"
            if cf.get("stage3_step_ms") else "")
    needs = (f"issue 13's forward target needs {100 * need['issue13_forward']:.0f} % of the ceiling"
             + (f", its step target {100 * need['issue13_train_step']:.0f} %" if need.get("issue13_train_step") else ""))
    return [f"compute floor at this run's conv3d ceiling: forward {cf['forward_gflop']:.2f} GFLOP -> "
            f"{cf['forward_ms']:.0f} ms{step}; {needs} for these FLOPs"]


def _branch_lines(res: dict) -> list[str]:
    out = []
    if res.get("parameters_m"):
        out.append("parameters (M): " + ", ".join(f"{k} {v:.2f}" for k, v in res["parameters_m"].items()))
    mb, ob = res.get("main_branch"), res.get("object_branch")
    if mb:
        out.append(f"main branch, model(batch, stage=1): {mb['forward_stage1_ms']:.1f} ms, "
                   f"{mb['forward_stage1_gflop']:.2f} GFLOP, {mb['forward_stage1_gflops_achieved']:.1f} GFLOP/s")
    if ob and "head_nms_fusion_ms" in ob:
        hn = ob["head_nms_fusion_ms"]
        out.append(f"object branch: head {ob['head_ms']:.1f} ms, head + NMS {ob['head_nms_ms']:.1f} ms, fusion I "
                   f"{ob['fusion_deformable_ms']:.1f} / II {ob['fusion_concat_ms']:.1f} ms; total I {hn['I']:.1f}, II {hn['II']:.1f} ms")
    return out


def markdown(res: dict) -> str:
    """The figures as Markdown tables (for docs/benchmarks.md and the README)."""
    f, t, g, r, m = res["forward_ms"], res["train_step_ms"], res["gflops"], res["ratios"], res["machine"]
    mem = res["peak_mem_mb"]
    out = [f"Measured with `python -m ocsop_lite bench --preset {res['preset']} --device {res['device']}` "
           f"(torch {res['torch']}, {res['threads']} threads, median of {res['reps']} {'cold (--quick)' if res['quick'] else 'warm'} runs, batch 1) on "
           f"{m['cpu']}{', ' + m['gpu'] if m.get('gpu') else ''} ({m['cores']} cores); load average "
           f"{res['load_before'][0]:.2f} before, {res['load_after'][0]:.2f} after. Ceilings in the same run: "
           f"matmul {m['matmul_gflops']:.1f} GFLOP/s (n = {m['matmul_n']}), conv3d {m['conv3d_gflops']:.1f} GFLOP/s "
           f"({m['conv3d_shape']}), copy {m['copy_gbs']:.1f} GB/s.", "",
           "| stage | forward ms | train step ms | GFLOP | GFLOP/s | time / floor | peak mem MB (fwd, increase) |",
           "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for k in (*STAGES, "total"):
        tf = r["to_floor"].get(k)
        out.append(f"| {k} | {f[k]:.1f} | {'-' if k not in t else f'{t[k]:.1f}'} | {g['count'][k]:.3f} | {g['achieved'][k]:.1f} | "
                   f"{'-' if tf is None else f'{tf:.1f}'} | {mem['forward'][k]:.1f} |")
    ts = res["train_stage_ms"]
    out += ["", f"Training steps (forward + backward + AdamW): stage 1 {ts['stage1']:.0f} ms, stage 2 {ts['stage2']:.0f} ms, "
            f"stage 3 {ts['stage3']:.0f} ms (= `train_step_ms.total`), sum {ts['sum_of_stages']:.0f} ms. "
            f"Process peak RSS {mem['process_peak_rss']:.0f} MB.", ""]
    branch = _branch_lines(res)
    if branch:
        out += [f"- {line}" for line in branch] + [""]
    rt = res["reference_ms"]
    sp = r["speedup"]
    out += ["| ours vs | problem | ours ms | reference ms | speed-up |", "| --- | --- | ---: | ---: | ---: |",
            f"| lifting scatter loop | {rt['lifting_problem']} | {rt['lifting_gather_ms']:.2f} | "
            f"{rt['lifting_scatter_reference_ms']:.0f} | {sp['lifting_vs_scatter_reference']:.0f}x |",
            f"| deformable attention loop | {rt['deformable_attention_problem']} | {rt['deformable_attention_core_ms']:.2f} | "
            f"{rt['deformable_attention_reference_ms']:.0f} | {sp['deformable_attention_vs_loop_reference']:.0f}x |",
            f"| Python-loop NMS (pairwise IoU calls) | 50 street candidates | {rt['nms_ours_ms']:.2f} | "
            f"{rt['nms_python_loop_ms']:.0f} | {sp['nms_vs_python_loop']:.0f}x |"]
    if "iou_vs_shapely_loop" in sp:
        out += [f"| shapely IoU, pair loop | {rt['iou_problem']} | {rt['iou_ours_ms']:.2f} | {rt['iou_shapely_loop_ms']:.0f} | "
                f"{sp['iou_vs_shapely_loop']:.0f}x |",
                f"| shapely 2 IoU, vectorised | {rt['iou_problem']} | {rt['iou_ours_ms']:.2f} | "
                f"{rt['iou_shapely_vectorised_ms']:.1f} | {sp['iou_vs_shapely_vectorised']:.1f}x |",
                f"| shapely NMS, Python loop | 50 street candidates | {rt['nms_ours_ms']:.2f} | {rt['nms_shapely_loop_ms']:.0f} | "
                f"{sp['nms_vs_shapely_loop']:.0f}x |"]
    out += ["", "| grid scale | output grid | lifting grid | forward ms |", "| --- | --- | --- | ---: |"]
    out += [f"| {row['scale']} | {'x'.join(map(str, row['grid']))} | {'x'.join(map(str, row['lift_grid']))} | "
            f"{row['forward_ms']:.0f} |" for row in res["scaling"]["grid"]]
    out += ["", "| boxes N | layout | pairs overlapping | IoU N x N ms | NMS ms |", "| ---: | --- | ---: | ---: | ---: |"]
    for row in res["scaling"]["boxes"]:
        if row.get("error"):
            out.append(f"| {row['n']} | {row['layout']} | - | failed: {row['error'][:60]} | - |")
        else:
            out.append(f"| {row['n']} | {row['layout']} | {row['overlapping_pairs']:.3f} | {row['iou_ms']:.1f} | {row['nms_ms']:.1f} |")
    full = res.get("full")
    if full:
        bd = ", ".join(f"{k} {v / 1e3:.1f} s" for k, v in full.get("stage_breakdown_ms", {}).items())
        out += ["", f"Full preset forward ({'x'.join(map(str, full.get('grid', [])))} grid): {full['forward_ms'] / 1e3:.1f} s, "
                f"peak RSS {full['peak_mb']:.0f} MB{' (' + bd + ')' if bd else ''}."
                + (f" One stage-3 training step: {full['train_step_stage3_ms'] / 1e3:.1f} s, peak RSS "
                   f"{full['train_step_stage3_peak_mb']:.0f} MB." if full.get("train_step_stage3_ms") else "")]
    out += ["", "| target | measured | target | verdict |", "| --- | ---: | ---: | --- |"]
    for tg in res["targets"]:
        if tg["measured"] is None:
            verdict, val = "not measured", "-"
        else:
            val = f"{tg['measured']:.3g}"
            verdict = "met" if tg["met"] else f"missed by {tg['missed_by']:.3g} ({tg['missed_by_factor']:.2f}x)"
        out.append(f"| {tg['name']} | {val} | {tg['target']:g} | {verdict} |")
    if res["notes"]:
        out += [""] + [f"- {n}" for n in res["notes"]]
    return "\n".join(out) + "\n"
