"""``run_benchmark`` and its sections; every section returns plain numbers for the JSON.

    res = run_benchmark(preset="lite", device="cpu", quick=True, skip_full=True)

Sections, in the order they run (what each key means: ``ocsop_lite/bench/__init__.py``):
``machine_ceilings`` -> ``forward_section`` -> ``training_section`` -> ``model_forward``
-> ``floors`` -> ``reference_section`` -> ``branch_section`` -> profile -> ``grid_scaling``
+ ``box_scaling`` -> ``full_section`` -> ``synthetic_frame``.
"""
from __future__ import annotations

import contextlib
import gc
import os
import platform
import statistics
import time

import torch

from ..config import SCENE_SIZE, get_config
from ..threads import choose_threads, tune_allocator
from .measure import (count_flops, count_work, cpu_name, machine_ceilings, peak_mem, process_peak_rss_mb,
                      profile_top, set_default_warmup, time_ms)
from .references import nms_python_loop, shapely_iou, shapely_iou_vectorised
from .tables import TARGETS, target_verdicts
from .workload import STAGES, Workload, random_boxes


# --------------------------------------------------------------------------- forward
def forward_section(w: Workload, inputs: dict, reps: int) -> dict:
    """Each part alone on the inputs the model gave it, and the whole forward: time, work, memory."""
    m = w.model
    a = {k: inputs[k] for k in STAGES}
    fwd = {
        "edd": lambda: m.edd(*a["edd"][0]),
        "lifting": lambda: m.soft_lift(*a["lifting"][0]),
        "unet": lambda: m.unet(*a["unet"][0]),
        "detector": lambda: m.detector(*a["detector"][0], **a["detector"][1]),
        "nms": lambda: m.select_boxes(*a["nms"][0]),
        "fusion": lambda: m.fusion(*a["fusion"][0]),
        "total": lambda: w.forward(3),
    }
    r = {"forward": {}, "forward_min": {}, "flops": {}, "bytes": {}, "mem": {}}
    for name, fn in fwd.items():
        t = time_ms(fn, device=w.device, reps=reps * (3 if name in ("nms", "fusion", "detector", "lifting") else 1))
        r["forward"][name], r["forward_min"][name] = t["median"], t["min"]
        r["flops"][name], r["bytes"][name] = count_work(fn)
        r["mem"][name] = peak_mem(fn, w.device)
    return r


# --------------------------------------------------------------------------- training
def _cotangent_loss(tensors, seed: int = 1) -> torch.Tensor:
    """sum_i <t_i, c_i> with fixed random c_i: backward costs what the real loss's backward costs."""
    g = torch.Generator().manual_seed(seed)
    total = 0
    for t in tensors:
        c = torch.randn(t.shape, generator=g).to(t)
        total = total + (t * c).sum()
    return total


def _leaf(t):
    return [x.detach().clone().requires_grad_(True) for x in t] if isinstance(t, list) else \
        t.detach().clone().requires_grad_(True)


def optimiser_step(w: Workload, stage: int, params, opt) -> None:
    """One step of ``training.train_stage``'s loop: the model's forward at ``stage``,
    ``stage_loss``, backward, gradient clipping (cfg.train.grad_clip), AdamW."""
    from ..training import stage_loss

    cfg, m = w.cfg, w.model
    loss = stage_loss(w.forward(stage), w.batch, cfg, stage, detector=m.detector)["total"]
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if cfg.train.grad_clip:
        torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
    opt.step()


def training_section(w: Workload, inputs: dict, reps: int, autocast, heavy: bool = False) -> dict:
    """Per part: forward + backward + AdamW of that part alone (its inputs require grad, as
    inside the model); per training stage: ``optimiser_step`` after ``configure_stage``.
    ``heavy`` (the full preset on a CPU, seconds per step): no per-part steps, and each stage
    step is one call that gives both its time and its peak memory."""
    from .. import losses
    from ..training import configure_stage, optimiser, stage_loss

    cfg, m, b, dev = w.cfg, w.model, w.batch, w.device
    step_flops = None
    e = cfg.edd
    o_edd, o_unet, o_det, o_fus = (optimiser(cfg, part.parameters()) for part in (m.edd, m.unet, m.detector, m.fusion))

    def step(o, loss):
        o.zero_grad(set_to_none=True)
        loss.backward()
        o.step()

    def s_edd():
        dl, content = m.edd(b["img"])
        depth = losses.depth_loss(dl, b["depth"], d_min=e.depth_min, d_max=e.depth_max, spacing=e.depth_spacing)
        step(o_edd, depth + _cotangent_loss(content))

    def s_lifting():
        _cotangent_loss([m.soft_lift(b, _leaf(inputs["depth_logits"]), _leaf(inputs["content"]))]).backward()

    def s_unet():
        logits = m.unet(_leaf(inputs["unet"][0][0]))
        step(o_unet, stage_loss({"ssc_logits": logits}, b, cfg, 1)["total"])

    def s_detector():
        with w.candidates(False):                                  # the head learns from its own outputs
            det = m.detector(_leaf(inputs["detector"][0][0]), gt_boxes=b["boxes"])
        step(o_det, stage_loss({"det": det}, b, cfg, 2, detector=m.detector)["total"])

    def s_nms():
        with torch.no_grad():
            m.select_boxes(*inputs["nms"][0])

    def s_fusion():
        latent, boxes, vectors = inputs["fusion"][0]
        step(o_fus, _cotangent_loss([m.fusion(_leaf(latent), boxes, vectors)]))

    per_part = {"edd": s_edd, "lifting": s_lifting, "unet": s_unet, "detector": s_detector, "nms": s_nms,
                "fusion": s_fusion}
    train, stages, mem = {}, {}, {}
    try:
        with autocast:
            m.train()
            m.requires_grad_(True)
            for name, fn in ({} if heavy else per_part).items():
                train[name] = time_ms(fn, device=dev, reps=reps)["median"]
            for stage in (1, 2, 3):
                params = configure_stage(m, stage, train_backbone=cfg.train.stage2_backbone)
                opt = optimiser(cfg, params)
                with w.candidates(stage == 3):                     # stage 2 trains the head on its own peaks
                    fn = lambda: optimiser_step(w, stage, params, opt)      # noqa: E731
                    if heavy:                                      # one call: its time and its peak memory
                        t0 = time.perf_counter()
                        mem[f"stage{stage}"] = peak_mem(fn, dev)
                        stages[f"stage{stage}"] = (time.perf_counter() - t0) * 1e3
                    else:
                        stages[f"stage{stage}"] = time_ms(fn, device=dev, reps=reps)["median"]
                        mem[f"stage{stage}"] = peak_mem(fn, dev)
                        if stage == 3:                             # one more step, counted (not timed)
                            step_flops = count_flops(fn)
    finally:
        m.requires_grad_(True)
        m.eval()
    train["total"] = stages["stage3"]
    stages["sum_of_stages"] = stages["stage1"] + stages["stage2"] + stages["stage3"]
    return {"train": train, "stages": stages, "mem": mem, "stage3_flops": step_flops}


def compute_floor(forward_flops: float, step_flops: float | None, conv3d_gflops: float, targets: dict) -> dict:
    """What the model's FLOPs alone cost at this run's conv3d ceiling: the whole forward and a
    stage-3 step (forward + backward as FlopCounterMode counts them: matmuls and convolutions)
    divided by the ceiling, and the share of the ceiling that issue 13's forward / step
    targets need for these FLOPs (above 1: not reachable by kernels alone, only with fewer
    FLOPs)."""
    ceil = conv3d_gflops * 1e9
    fwd_ms = forward_flops / ceil * 1e3
    step_ms = step_flops / ceil * 1e3 if step_flops else None
    return {"forward_gflop": forward_flops / 1e9, "stage3_step_gflop": step_flops / 1e9 if step_flops else None,
            "forward_ms": fwd_ms, "stage3_step_ms": step_ms,
            "ceiling_share_needed": {
                "issue13_forward": fwd_ms / targets["issue13_forward_total_ms"],
                "issue13_train_step": step_ms / targets["issue13_train_step_total_ms"] if step_ms else None}}


def model_forward(w: Workload, reps: int) -> tuple[float, int]:
    """``model(batch, stage=3)`` with the untrained detector's own candidates: (ms, boxes fused)."""
    with torch.no_grad(), w.candidates(False):
        t = time_ms(lambda: w.forward(3), device=w.device, reps=reps)["median"]
        kept = int(len(w.forward(3)["boxes"][0]))
    return t, kept


# --------------------------------------------------------------------------- references
def reference_section(w: Workload, quick: bool, reps: int, notes: list) -> tuple[dict, dict, dict]:
    """Speed-ups (reference / ours), the reference timings, and agreement checks."""
    from .. import geometry
    from ..model import fusion as fusion_mod
    from ..model.lifting import lift_features, lift_features_scatter_reference
    from ..model.nms import box_iou_bev, nms_rotated
    from ..testing import kitti_calib

    cfg = w.cfg
    dev = torch.device("cpu")                                  # references are CPU loops
    speed, times, checks = {}, {}, {}
    # soft lifting: gather (ours) vs the scatter loop, on a small problem the loop can finish
    dims, (h, wd), D, C = ((8, 8, 4), (4, 12), 4, 4) if quick else ((32, 32, 4), (12, 38), 16, 8)
    K, T = kitti_calib()
    vs = SCENE_SIZE[0] / dims[0]
    uv, _, depth, fov = geometry.vox2pix(T, K, dims, vs, cfg.grid.origin, 1220, 370)
    g = torch.Generator().manual_seed(3)
    feats = [torch.randn(1, C, h, wd, generator=g, dtype=torch.float64)]
    probs = [torch.randn(1, D, h, wd, generator=g, dtype=torch.float64).softmax(1)]
    kw = dict(proj_uv=torch.from_numpy(uv)[None], proj_depth=torch.from_numpy(depth)[None],
              fov_mask=torch.from_numpy(fov)[None], dims=dims, img_w=1220, img_h=370, d_min=2.0, d_max=60.0)
    t_ref = time_ms(lambda: lift_features_scatter_reference(feats, probs, **kw), device=dev, reps=1, warmup=0)
    t_fast = time_ms(lambda: lift_features(feats, probs, **kw), device=dev, reps=reps * 5)
    t_near = time_ms(lambda: lift_features(feats, probs, interpolate=False, **kw), device=dev, reps=reps * 5)
    diff = (lift_features(feats, probs, interpolate=False, **kw) - lift_features_scatter_reference(feats, probs, **kw)).abs().max()
    times["lifting_scatter_reference_ms"] = t_ref["median"]
    times["lifting_gather_ms"], times["lifting_gather_nearest_ms"] = t_fast["median"], t_near["median"]
    times["lifting_problem"] = f"grid {dims}, one {h}x{wd} scale, D={D}, C={C}, float64"
    speed["lifting_vs_scatter_reference"] = t_ref["median"] / t_fast["median"]
    checks["lifting_nearest_vs_scatter_max_abs"] = float(diff)
    # deformable attention: the model's sizes (Q = max_boxes queries into the latent grid)
    f = w.model.fusion.attn
    Xl, Yl, Zl = cfg.grid.latent_dims
    M, Kp, Dh = f.heads, f.points, f.dim // f.heads
    Q = cfg.det.max_boxes if not quick else 4
    value = torch.randn(1, M, Dh, Xl, Yl, Zl, generator=g)
    loc = torch.rand(1, Q, M, Kp, 3, generator=g) * 2.2 - 1.1
    wts = torch.rand(1, Q, M, Kp, generator=g).softmax(-1)
    t_ref = time_ms(lambda: fusion_mod.deformable_attention_reference(value, loc, wts), device=dev, reps=1)
    t_fast = time_ms(lambda: fusion_mod.deformable_attention_core(value, loc, wts), device=dev, reps=reps * 5)
    checks["deformable_attention_max_abs"] = float((fusion_mod.deformable_attention_core(value, loc, wts)
                                                    - fusion_mod.deformable_attention_reference(value, loc, wts)).abs().max())
    times["deformable_attention_reference_ms"], times["deformable_attention_core_ms"] = t_ref["median"], t_fast["median"]
    times["deformable_attention_problem"] = f"Q={Q}, M={M}, K={Kp}, Dh={Dh}, latent {Xl}x{Yl}x{Zl}"
    speed["deformable_attention_vs_loop_reference"] = t_ref["median"] / t_fast["median"]
    # rotated IoU vs shapely, and NMS vs Python loops, on the 50 street candidates
    boxes, scores, thr = w.cand_boxes.cpu(), w.cand_scores.cpu(), cfg.det.nms_iou
    t_ours = time_ms(lambda: box_iou_bev(boxes, boxes), device=dev, reps=reps * 5)
    times["iou_ours_ms"] = t_ours["median"]
    keep_ours = nms_rotated(boxes, scores, thr)
    t_nms = time_ms(lambda: nms_rotated(boxes, scores, thr), device=dev, reps=reps * 5)
    t_loop = time_ms(lambda: nms_python_loop(boxes, scores, thr), device=dev, reps=1)
    checks["nms_python_loop_same_keep"] = bool(torch.equal(nms_python_loop(boxes, scores, thr), keep_ours))
    checks["nms_kept"] = int(len(keep_ours))
    times["nms_ours_ms"], times["nms_python_loop_ms"] = t_nms["median"], t_loop["median"]
    speed["nms_vs_python_loop"] = t_loop["median"] / t_nms["median"]
    try:
        import shapely  # noqa: F401  (test-only dependency of the package)
    except ImportError:
        notes.append("shapely is not installed: the polygon-library IoU / NMS rows are skipped")
        return speed, times, checks
    t_sh = time_ms(lambda: shapely_iou(boxes, boxes), device=dev, reps=1)
    t_shv = time_ms(lambda: shapely_iou_vectorised(boxes, boxes), device=dev, reps=reps)
    checks["iou_vs_shapely_max_abs"] = float((box_iou_bev(boxes.double(), boxes.double()) - shapely_iou_vectorised(boxes, boxes)).abs().max())
    times["iou_shapely_loop_ms"], times["iou_shapely_vectorised_ms"] = t_sh["median"], t_shv["median"]
    times["iou_problem"] = f"{len(boxes)} x {len(boxes)} street candidates"
    speed["iou_vs_shapely_loop"] = t_sh["median"] / t_ours["median"]
    speed["iou_vs_shapely_vectorised"] = t_shv["median"] / t_ours["median"]
    t_nsh = time_ms(lambda: nms_python_loop(boxes, scores, thr, shapely_iou), device=dev, reps=1)
    times["nms_shapely_loop_ms"] = t_nsh["median"]
    speed["nms_vs_shapely_loop"] = t_nsh["median"] / t_nms["median"]
    return speed, times, checks


# --------------------------------------------------------------------------- the two branches
def branch_section(w: Workload, inputs: dict, forward: dict, reps: int) -> tuple[dict, dict, dict]:
    """(parameters_m per setting, main_branch, object_branch): the figures docs/model.md and
    docs/object_branch.md quote. The main branch is the model's stage-1 forward (EDD,
    lifting, U-Net: what setting III runs); the object branch adds setting II's
    concatenation fusion on the same latent and boxes."""
    from ..config import SETTINGS
    from ..model.ocsop import build_model

    cfg, dev, m = w.cfg, w.device, w.model
    params, concat = {}, None
    for name in SETTINGS:
        built = m if name == w.setting else build_model(cfg, name)
        params[name] = sum(p.numel() for p in built.parameters()) / 1e6
        if name == "II":
            concat = built.fusion.to(dev).eval()
        elif built is not m:
            del built
    stage1 = lambda: w.forward(1)                                 # noqa: E731
    t1 = time_ms(stage1, device=dev, reps=reps)
    fl1 = count_flops(stage1)
    main = {"forward_stage1_ms": t1["median"], "forward_stage1_min_ms": t1["min"], "forward_stage1_gflop": fl1 / 1e9,
            "forward_stage1_gflops_achieved": fl1 / 1e9 / (t1["median"] / 1e3),
            "parts_sum_ms": forward["edd"] + forward["lifting"] + forward["unet"]}
    obj = {"head_ms": forward["detector"], "head_nms_ms": forward["detector"] + forward["nms"],
           "fusion_deformable_ms": forward["fusion"]}
    if concat is not None:
        args = inputs["fusion"][0]
        obj["fusion_concat_ms"] = time_ms(lambda: concat(*args), device=dev, reps=reps * 3)["median"]
        obj["head_nms_fusion_ms"] = {"I": obj["head_nms_ms"] + obj["fusion_deformable_ms"],
                                     "II": obj["head_nms_ms"] + obj["fusion_concat_ms"]}
    return params, main, obj


# --------------------------------------------------------------------------- scaling
def grid_scaling(preset: str, scales, reps: int, dev: torch.device, autocast) -> list:
    """The whole forward at grid divisors ``scales``."""
    rows = []
    for s in scales:
        cs = get_config(preset, scale=s)
        ws = Workload(cs, dev)
        with torch.no_grad(), autocast:
            r = time_ms(lambda: ws.forward(3), device=dev, reps=reps if s >= 2 else max(1, reps // 3))
        rows.append({"scale": s, "grid": list(cs.grid.dims), "lift_grid": list(cs.grid.lift_dims),
                     "forward_ms": r["median"]})
        del ws
        gc.collect()
    return rows


def box_scaling(sizes, reps: int, notes: list, dev: torch.device, worst_case: bool = False) -> dict:
    """Rotated IoU (N x N) and NMS (N candidates) against N, on ``dev``; street density and a
    dense pile (every pair clipped: N <= 300, plus N = 1000 once when ``worst_case``)."""
    from ..model.nms import box_iou_bev, nms_rotated

    rows = []
    for n in sizes:
        for layout, spread in (("street", 51.2), ("dense", 3.0)):
            if layout == "dense" and n > 300 and not (worst_case and n == 1000):
                continue                                      # seconds per call, one size is enough
            bx = random_boxes(n, spread=spread, seed=n).to(dev)
            sc = torch.rand(n, generator=torch.Generator().manual_seed(n)).to(dev)
            worst = layout == "dense" and n > 300                 # one cold call each: the first IoU warms
            r = 1 if worst else max(1, reps if n <= 200 else reps // 2)
            kw = {"warmup": 0} if worst else {}
            try:
                iou = box_iou_bev(bx, bx)
                rows.append({"n": n, "layout": layout,
                             "overlapping_pairs": float(((iou > 0).sum() - n) / max(1, n * n - n)),
                             "iou_ms": time_ms(lambda: box_iou_bev(bx, bx), device=dev, reps=r, **kw)["median"],
                             "nms_ms": time_ms(lambda: nms_rotated(bx, sc, 0.7), device=dev, reps=r, **kw)["median"]})
            except RuntimeError as e:                         # a failure of the IoU is a finding, not a crash
                rows.append({"n": n, "layout": layout, "iou_ms": None, "nms_ms": None, "error": str(e)[:200]})
                notes.append(f"rotated IoU failed on {n} float32 {layout} boxes: {str(e)[:120]}")
    return {"boxes": rows}


# --------------------------------------------------------------------------- full preset, data
def full_section(dev: torch.device, autocast) -> dict:
    """The full preset's forward: peak memory (first call, doubles as the warm-up), then timed calls."""
    cf = get_config("full")
    wf = Workload(cf, dev)
    with torch.no_grad(), autocast:
        mem = peak_mem(lambda: wf.forward(3), dev)
        n_full = 2 if dev.type == "cpu" else 5                          # seconds each on a CPU
        with wf.probe() as calls:                                       # the parts' share of the same calls
            r = time_ms(lambda: wf.forward(3), device=dev, reps=n_full, warmup=0)
        bd = {name: sum(c["ms"] for c in cs) / n_full for name, cs in calls.items() if cs}
    step = full_train_step(wf, autocast)
    del wf
    gc.collect()
    return {"forward_ms": r["median"], "forward_min_ms": r["min"], "reps": r["reps"],
            "peak_mb": mem["peak_mb"], "delta_mb": mem["delta_mb"], "stage_breakdown_ms": bd,
            "train_step_stage3_ms": step["ms"], "train_step_stage3_peak_mb": step["peak_mb"],
            "grid": list(cf.grid.dims), "lift_grid": list(cf.grid.lift_dims), "image_hw": list(cf.image.input_hw)}


def full_train_step(w: Workload, autocast) -> dict:
    """One stage-3 training step of the full preset (forward, losses, backward, AdamW): one call
    (after a warm-up call), its time and the process's peak memory during it."""
    from ..training import configure_stage, optimiser

    params = configure_stage(w.model, 3, train_backbone=w.cfg.train.stage2_backbone)
    opt = optimiser(w.cfg, params)
    fn = lambda: optimiser_step(w, 3, params, opt)      # noqa: E731
    try:
        w.model.train()
        with autocast, w.candidates(True):
            fn()                                        # warm-up (allocator, oneDNN primitives)
            t0 = time.perf_counter()
            mem = peak_mem(fn, w.device)
            ms = (time.perf_counter() - t0) * 1e3
    finally:
        w.model.eval()
    return {"ms": ms, "peak_mb": mem["peak_mb"]}


def synthetic_frame(sequence: str = "08", seed: int = 0, preset: str = "lite") -> dict:
    """One synthetic frame, made twice: at full resolution by ``generate_frame`` (scene, render,
    voxels, masks, boxes: what ``make-data`` writes) and as the lite training item of the
    stream (``stream.render_item``: the network input's image, the output grid's target).
    Each: a warm-up frame, then the median of frames 1-5 (a frame's cost varies with its
    scene by about a third, so two frames were not enough).  Returns {"full": ms, "lite": ms,
    "full_parts": {...}, "lite_parts": {...}} (the generators' own per-part timings, ms)."""
    from ..data.synthetic import camera_for_sequence, generate_frame
    from ..data.synthetic.stream import render_item

    def timed(make):
        make(0)                                               # warm (imports, caches)
        runs = []
        for index in range(1, 6):
            t0 = time.perf_counter()
            frame = make(index)
            runs.append(((time.perf_counter() - t0) * 1e3, frame.get("timings", {})))
        ms = statistics.median(t for t, _ in runs)
        parts = min(runs, key=lambda r: abs(r[0] - ms))[1]
        return ms, {k: v * 1e3 for k, v in parts.items()}

    camera = camera_for_sequence(sequence)
    cfg = get_config(preset)
    full, full_parts = timed(lambda i: generate_frame(seed, i, camera))
    lite, lite_parts = timed(lambda i: render_item(cfg, seed, i))
    return {"full": full, "lite": lite, "full_parts": full_parts, "lite_parts": lite_parts}


def frame_step_pairs(w: Workload, autocast, frames=range(1, 6), seed: int = 0) -> dict:
    """Issue 12's ratio measured in adjacent pairs: for each stream frame of ``frames`` (those
    ``synthetic_frame`` times), one stage-3 optimiser step of the workload (as
    ``training_section`` times it), then that frame's ``stream.render_item`` at the workload's
    preset, back to back, so that the two see the same phase of the machine.  (On the 2-core
    machines of this project the speed of the same command drifts by up to 30 % within minutes,
    and ``train_stage_ms.stage3`` and ``synthetic_frame_lite_ms`` are taken a minute apart.)
    After one warm-up step and frame 0.  Returns {"pairs_ms": [[step, frame], ...], "ratios":
    [frame / step, ...], "median_ratio", "frames"}."""
    from ..data.synthetic.stream import render_item
    from ..training import configure_stage, optimiser

    cfg, m = w.cfg, w.model
    pairs = []
    try:
        with autocast:
            m.train()
            params = configure_stage(m, 3, train_backbone=cfg.train.stage2_backbone)
            opt = optimiser(cfg, params)
            with w.candidates(True):
                optimiser_step(w, 3, params, opt)                  # warm
                render_item(cfg, seed, 0)
                sync = torch.cuda.synchronize if w.device.type == "cuda" else (lambda: None)
                for index in frames:
                    sync()
                    t0 = time.perf_counter()
                    optimiser_step(w, 3, params, opt)
                    sync()
                    t1 = time.perf_counter()
                    render_item(cfg, seed, index)
                    t2 = time.perf_counter()
                    pairs.append([(t1 - t0) * 1e3, (t2 - t1) * 1e3])
    finally:
        m.requires_grad_(True)
        m.eval()
    ratios = [f / st for st, f in pairs]
    return {"pairs_ms": pairs, "ratios": ratios, "median_ratio": statistics.median(ratios),
            "frames": list(frames)}


# --------------------------------------------------------------------------- the run
def run_benchmark(*, preset: str = "lite", device: str = "cpu", quick: bool = False, skip_full: bool = False,
                  reps: int | None = None, threads: int | None = None, bf16: bool = False, log=None) -> dict:
    """Run everything; returns the JSON-ready result (see the package docstring for the keys)."""
    from ..runtime import resolve_device

    t_start = time.perf_counter()
    _log = log or (lambda msg: None)
    log = lambda msg: _log(f"{time.perf_counter() - t_start:6.1f} s  {msg}")      # noqa: E731
    dev = resolve_device(device)
    if threads:
        torch.set_num_threads(threads)
    heavy = preset == "full" and dev.type == "cpu"          # seconds per call: one call per figure
    reps = reps or (1 if quick or heavy else 7)
    set_default_warmup(0 if quick or heavy else 1)
    notes: list[str] = []
    if heavy:
        notes.append("full preset on a CPU: one call per figure (no warm-up), no per-part training steps, "
                     "grid scaling at scales 4 and 2 only")
    allocator = tune_allocator()          # the CLI applied it already; again for an in-process call (idempotent)
    res: dict = {"preset": preset, "device": str(dev), "quick": quick, "heavy": heavy,
                 "threads": torch.get_num_threads(), "torch": torch.__version__,
                 "thread_policy": {"wait_policy": os.environ.get("OMP_WAIT_POLICY", "(libgomp default: spin)"),
                                   "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
                                   "allocator": allocator},
                 "load_before": list(os.getloadavg()), "reps": reps}
    res["machine"] = {"cpu": cpu_name(), "cores": os.cpu_count(), "platform": platform.platform()}
    if dev.type == "cuda":
        res["machine"]["gpu"] = torch.cuda.get_device_name(dev)
    from ..runtime import autocast as _autocast

    autocast = _autocast(dev, True) if bf16 else contextlib.nullcontext()
    res["bf16"] = bool(bf16)

    log("machine ceilings")
    res["machine"].update(machine_ceilings(dev, quick, max(3, reps // 2) if not quick else 1))
    cfg = get_config(preset)
    w = Workload(cfg, dev)
    with autocast:
        inputs = w.stage_inputs()
    log("forward per stage")
    with torch.no_grad(), autocast:
        fw = forward_section(w, inputs, reps)
        res["kept_boxes"] = int(len(w.forward(3)["boxes"][0]))
        res["forward_total_breakdown_ms"] = w.breakdown(3)
    forward, flops, nbytes, mem_fwd = fw["forward"], fw["flops"], fw["bytes"], fw["mem"]
    res["forward_ms"], res["forward_min_ms"] = forward, fw["forward_min"]
    log("training steps")
    tr = training_section(w, inputs, reps, autocast, heavy=heavy)
    train, mem_train = tr["train"], tr["mem"]
    step_flops = tr["stage3_flops"]
    res["train_step_ms"], res["train_stage_ms"] = train, tr["stages"]
    res["samples_per_s"] = {k: 1e3 / v for k, v in {**train, **{k: v for k, v in tr["stages"].items()
                                                                 if k != "sum_of_stages"}}.items()}
    with autocast:
        res["model_forward_ms"], res["model_forward_kept_boxes"] = model_forward(w, reps)

    m = res["machine"]
    peak_flops = max(m["matmul_gflops"], m["conv3d_gflops"]) * 1e9
    bw = m["copy_gbs"] * 1e9
    gfl = {k: v / 1e9 for k, v in flops.items()}
    res["gflops"] = {"count": gfl, "achieved": {k: gfl[k] / (forward[k] / 1e3) for k in forward},
                     "bytes_mb": {k: v / 2 ** 20 for k, v in nbytes.items()}}
    floors = {k: max(flops[k] / peak_flops, nbytes[k] / bw) * 1e3 for k in forward}
    res["floor_ms"] = floors
    res["ratios"] = {"to_floor": {k: forward[k] / floors[k] if floors[k] > 0 else None for k in forward},
                     "unet_fraction_of_conv3d_ceiling": res["gflops"]["achieved"]["unet"] / m["conv3d_gflops"]}
    res["compute_floor"] = compute_floor(flops["total"], step_flops, m["conv3d_gflops"], TARGETS)
    log("references")
    speed, ref_times, checks = reference_section(w, quick, reps, notes)
    res["ratios"]["speedup"], res["reference_ms"], res["checks"] = speed, ref_times, checks
    log("main and object branch")
    with torch.no_grad(), autocast:
        res["parameters_m"], res["main_branch"], res["object_branch"] = branch_section(w, inputs, forward, reps)
    log("profile")
    with torch.no_grad(), autocast:
        res["profile_forward_top_ops"] = profile_top(lambda: w.forward(3), dev)
    if preset == "lite" and not quick:
        log("a stage-3 step, then a lite stream frame: five pairs")
        res["synthetic_frame_lite_vs_step"] = frame_step_pairs(w, autocast)
    mem_base = peak_mem(lambda: None, dev)["peak_mb"]
    del w, inputs
    gc.collect()

    log("scaling")
    res["scaling"] = {"grid": grid_scaling(preset, (4,) if quick else ((4, 2) if heavy else (4, 2, 1)), reps, dev,
                                           autocast)}
    sizes = (20, 50, 100) if quick else (20, 50, 100, 200, 500, 1000)
    res["scaling"].update(box_scaling(sizes, reps, notes, dev, worst_case=not quick))

    res["full"] = None
    if skip_full:
        notes.append("full preset forward skipped (--skip-full)")
    elif preset == "full":
        res["full"] = {"forward_ms": forward["total"], "peak_mb": mem_fwd["total"]["peak_mb"],
                       "train_step_stage3_ms": train["total"],
                       "train_step_stage3_peak_mb": mem_train["stage3"]["peak_mb"],
                       "grid": list(cfg.grid.dims), "lift_grid": list(cfg.grid.lift_dims),
                       "image_hw": list(cfg.image.input_hw),
                       "note": "this run's own figures (preset full): forward_ms.total and train_stage_ms.stage3"}
    else:
        # the full preset as a full run would use the CPU: --threads, else every free CPU (the lite
        # cap is the lite preset's, threads.py); the lite figures above keep the lite count
        lite_threads = torch.get_num_threads()
        if dev.type == "cpu":
            torch.set_num_threads(choose_threads(threads)[0])
        log(f"full preset forward ({torch.get_num_threads()} threads)")
        try:
            res["full"] = full_section(dev, autocast)
            res["full"]["threads"] = torch.get_num_threads()
        finally:
            torch.set_num_threads(lite_threads)
    for key in ("synthetic_frame_ms", "synthetic_frame_parts_ms", "synthetic_frame_lite_ms", "synthetic_frame_lite_parts_ms"):
        res[key] = None
    if quick:
        notes.append("synthetic frame skipped (--quick)")
        notes.append("--quick is a smoke run (cold single calls, small ceilings and references): "
                     "its figures and target verdicts are not benchmarks")
    else:
        log("synthetic frame")
        sf = synthetic_frame()
        res["synthetic_frame_ms"], res["synthetic_frame_parts_ms"] = sf["full"], sf["full_parts"]
        res["synthetic_frame_lite_ms"], res["synthetic_frame_lite_parts_ms"] = sf["lite"], sf["lite_parts"]
        if res.get("synthetic_frame_lite_vs_step"):
            notes.append("issue 12's ratio: the median of five adjacent (stage-3 step, lite frame) pairs "
                         "(synthetic_frame_lite_vs_step); from the separate medians, taken a minute apart: "
                         f"{sf['lite'] / train['total']:.3f}")

    res["peak_mem_mb"] = {"forward": {k: v["delta_mb"] for k, v in mem_fwd.items()},
                          "train_stage": {k: v["delta_mb"] for k, v in mem_train.items()},
                          "forward_total_absolute": mem_fwd["total"]["peak_mb"],
                          "process_baseline_rss": mem_base,
                          "process_peak_rss": process_peak_rss_mb(),
                          "full_forward": (res["full"] or {}).get("peak_mb"),
                          "method": mem_fwd["total"]["method"]}
    log("done")
    res["targets"] = target_verdicts(res)
    res["load_after"] = list(os.getloadavg())
    res["wall_s"] = time.perf_counter() - t_start
    res["notes"] = notes
    return res
