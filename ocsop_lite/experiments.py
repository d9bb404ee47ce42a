"""The paper's experiments, end to end: the controlled ablation (Table II) and the demo.

``run_seed`` runs the protocol below for one seed and evaluates every arm; ``ablation`` does
that for several seeds and writes Table II (mean ± std) as JSON and Markdown; ``demo`` (the
project's main job) makes the synthetic data, runs the protocol's main arms for one seed and
writes ``report.md`` + ``metrics.json`` + figures.

The paper says: Table II compares I (full model), II (concatenation instead of deformable
attention), III (no detection branch) and IV (no dual decoder, pseudo-LiDAR from an external
depth) on the SemanticKITTI validation set. It does not say how the runs were budgeted or
initialised.

We chose, so that a difference between arms is the architecture's and nothing else's:

* **Seed rule** (``build_model(cfg, setting, seed)``): every top-level module starts from
  weights seeded by (seed, module name), so the modules the settings share are identical at
  initialisation for the same seed.
* **Stage 1 once per seed.** Settings I, II and III share the EDD and the U-Net, and stage 1
  trains exactly those, so one stage-1 run (a setting-III model, ``seed{S}/stage1/stage1.pt``)
  is the common start of every arm that has an EDD. Each arm loads it (``training.load_shared``)
  and records the SHA-256 of its EDD + U-Net weights at its start (``start_sha256``): they
  are byte-identical across arms (tests/test_experiments.py).
* **Arms** (s1, s2, s3 = the preset's stage steps):

  ===============  ==========================================================================
  III (=SSC)       stage-1 SSC training continued for s3 steps: the SSC steps of I's stage 3
  III (=total)     continued for s2 + s3 steps: I's total number of updates after stage 1
  II, I            stage 2 (s2 steps, detection) then stage 3 (s3 steps, joint, head frozen)
  I (no fusion)    I's final model evaluated with the fusion bypassed (``fusion_mode="off"``):
                   what the detection loss did to the backbone, without what the fusion adds
  I (GT boxes)     I's final model evaluated with the ground-truth boxes fed to the fusion
                   (``fusion_mode="gt"``): what better boxes would give
  IV               its own stage 1 (it has no EDD; its U-Net starts from the same weights as
                   the others') for s1 + s2 + s3 steps, the same total budget
  ===============  ==========================================================================

* **One learning-rate rule for all arms:** every phase (stage 1, stage 2, stage 3, a III
  continuation, IV's stage 1) runs its own linear warm-up (``train.warmup``) and cosine
  decay to 0 over its own steps, at the same peak rate (``training.lr_at``). Why this and not
  one global cosine over the whole budget: I's stage 3 and III (=SSC) then see exactly the same
  sequence of rates on the same frames in the same order (the continuations draw stage 3's data
  order), so their difference is the object branch's; with a global curve III (=SSC) would
  either continue at the high rates right after stage 1 while I's stage 3 gets the tail, or
  would have to skip ahead. The restart after stage 1 is common to every arm. III (=total)
  gets one cosine over s2 + s3: the same number of updates as I, not the same schedule, which
  is what that arm is for. Nothing was measured to pick this rule.
* **Evaluation**, for every arm, on the validation split: the lite-grid metrics
  (``inference.evaluate_model``: the preset's grid, labels downsampled) and the official ones
  (``inference.official_scores``: predict -> evaluate at 256 x 256 x 32 against the
  full-resolution labels on disk, as a user scores a submission); detection AP and
  candidate recall after stage 2 and after stage 3, each from the model state it describes;
  the AbsRel of the depth the lifting reads.
* **Training data:** the on-disk training frames, or with ``stream=True`` the synthetic
  world's frames made on the fly (``training_sets``); validation is always the on-disk
  frames, because the official scores read their full-resolution labels.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shlex
import sys
import time
from pathlib import Path

from .config import SETTINGS, Config
from .config import setting as setting_spec
from .errors import UserError
from .io_utils import atomic_write_text

# the arms of the protocol, in the order they are reported
ARMS = ("I", "II", "III (=SSC)", "III (=total)", "IV", "I (no fusion)", "I (GT boxes)")
# the demo: I against III with the same SSC steps (III (=total), 700 more steps, is in the ablation:
# with it the demo does not fit its 10 minutes on 2 cores)
DEMO_ARMS = ("I", "III (=SSC)", "I (no fusion)", "I (GT boxes)")
STREAM_WORKERS = 1          # a streamed run makes its scenes in one worker process, beside the training step
ARM_SETTING = {"I": "I", "II": "II", "III (=SSC)": "III", "III (=total)": "III", "IV": "IV",
               "I (no fusion)": "I", "I (GT boxes)": "I"}
DIAGNOSTIC_MODE = {"I (no fusion)": "off", "I (GT boxes)": "gt"}      # evaluation-only arms of I's model
LR_RULE = ("every phase (stage 1, stage 2, stage 3, a III continuation, IV's stage 1) runs its own linear "
           "warm-up + cosine decay to 0 over its own steps, same peak lr; continuations draw stage 3's data order")


def setting_steps(cfg: Config, setting: str) -> tuple[int, int, int]:
    """Per-stage steps of a setting trained on its own under the equal-budget rule (the same
    total optimiser steps): I and II (s1, s2, s3); III and IV (s1 + s2 + s3, 0, 0). In the
    protocol III (=total) and IV have these totals."""
    s1, s2, s3 = cfg.train.steps
    if setting_spec(setting).detection:
        return (s1, s2, s3)
    return (s1 + s2 + s3, 0, 0)


def arm_steps(cfg: Config, n_ssc: int, n_det: int) -> dict[str, dict[str, int]]:
    """Optimiser steps of every phase of every trained arm (``training.default_steps``)."""
    from .training import default_steps

    s1, s2, s3 = default_steps(cfg, n_ssc, 1), default_steps(cfg, n_det, 2), default_steps(cfg, n_ssc, 3)
    return {"stage1": {"stage1": s1}, "III (=SSC)": {"continue": s3}, "III (=total)": {"continue": s2 + s3},
            "I": {"stage2": s2, "stage3": s3}, "II": {"stage2": s2, "stage3": s3}, "IV": {"stage1": s1 + s2 + s3}}


def expand_arms(arms) -> tuple[str, ...]:
    """The requested arms (names of ``ARMS``), plus I where a diagnostic of I is asked for."""
    arms = tuple(arms)
    bad = [a for a in arms if a not in ARMS]
    if bad:
        raise UserError(f"unknown arm {bad[0]!r}; the arms are {', '.join(ARMS)}")
    if any(a in DIAGNOSTIC_MODE for a in arms) and "I" not in arms:
        arms = ("I",) + arms
    return tuple(a for a in ARMS if a in arms)


def weights_sha256(model, prefixes=("edd.", "unet.")) -> str:
    """SHA-256 over the named tensors (sorted keys; name, dtype, shape and bytes) of the
    modules whose state-dict keys start with ``prefixes``."""
    import torch

    from .runtime import unwrap

    h = hashlib.sha256()
    sd = unwrap(model).state_dict()
    keys = sorted(k for k in sd if k.startswith(tuple(prefixes)))
    if not keys:
        raise ValueError(f"weights_sha256: the model has no tensors under {prefixes}")
    for k in keys:
        t = sd[k].detach().cpu().contiguous()
        h.update(f"{k}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


# --------------------------------------------------------------------------- data
def ensure_data(data_dir, *, frames: int, val_frames: int, seed: int, workers: int | None = None,
                progress: bool = True) -> Path:
    """Generate the synthetic data set into ``data_dir`` unless it already holds enough frames."""
    from .data.semantic_kitti import list_frames
    from .data.synthetic.writer import make_dataset

    data_dir = Path(data_dir)
    root = data_dir / "semantic_kitti"
    if (root / "sequences").is_dir():
        have = list_frames(root)
        if len(have) >= frames + val_frames:
            return data_dir
    make_dataset(data_dir, frames=frames, val_frames=val_frames, seed=seed, workers=workers, progress=progress)
    return data_dir


def datasets(cfg: Config, data_dir, *, train: bool = True):
    """(SSC training set, detection training set or None, SSC validation set) of a data folder;
    ``train=False``: (None, None, validation set), for runs that train on the stream."""
    from .data.dataset import SemanticKITTIDataset, build_datasets
    from .data.roots import resolve_roots

    ssc_root, det_root = resolve_roots(data_dir)
    if ssc_root is None:
        raise UserError(f"--data {data_dir}: the ablation and the demo need SemanticKITTI frames (sequences/)")
    ssc_train, det_train = build_datasets(cfg, ssc_root, det_root, split="train") if train else (None, None)
    ssc_val = SemanticKITTIDataset(ssc_root, cfg, split="val", cache=True)
    return ssc_train, det_train, ssc_val


def stream_available() -> bool:
    """Whether the synthetic world's on-the-fly training frames exist in this version."""
    try:
        from .data.synthetic import stream  # noqa: F401
    except ImportError:
        return False
    return hasattr(stream, "streaming_datasets")


def training_sets(cfg: Config, seed: int, disk_ssc, disk_det, *, stream: bool = False):
    """(SSC, detection) training sets of one seed: the on-disk ones, or with ``stream`` the hook
    ``ocsop_lite.data.synthetic.stream.streaming_datasets(cfg, seed)`` (frames made on the fly,
    the same for every arm of the seed). A clear error when that hook is not in this version."""
    if not stream:
        return disk_ssc, disk_det
    if not stream_available():
        raise UserError("--stream needs ocsop_lite.data.synthetic.stream.streaming_datasets (the synthetic world's "
                        "on-the-fly frames), which this version does not have; run without --stream")
    from .data.synthetic.stream import streaming_datasets

    return streaming_datasets(cfg, seed, reuse=cfg.train.stream_reuse, det_reuse=cfg.train.det_stream_reuse)


def stream_workers(cfg: Config, stream: bool) -> Config:
    """``cfg`` with the stream made in ``STREAM_WORKERS`` worker process(es) when a streamed run
    leaves ``train.num_workers`` at 0 (an explicit value is kept).  The batches are the same in
    or out of process (``training.batches``), so only the time changes: measured on the quiet
    machine, 200 lite III steps of one ablation seed take 70 s with the worker against 110 s
    with the frames made in the training process, with bit-identical metrics (docs/chain.md)."""
    if stream and cfg.train.num_workers == 0:
        return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, num_workers=STREAM_WORKERS))
    return cfg


def stream_frames_label(cfg: Config) -> str:
    """How often a streamed training run sees a new scene (``train.stream_reuse``,
    ``train.det_stream_reuse``), for the reports and the ablation's JSON."""
    def every(n: int) -> str:
        return "every step" if n == 1 else f"every {n} steps"
    r, d = cfg.train.stream_reuse, cfg.train.det_stream_reuse
    return f"a new scene {every(r)}" + ("" if d == r else f" (detection stream: {every(d)})")


@dataclasses.dataclass
class Data:
    ssc_train: object
    det_train: object
    ssc_val: object
    collate: object


# --------------------------------------------------------------------------- one seed
def _phase(model, ds, data: Data, cfg, *, setting, stage, steps, out_dir, name, device, resume, progress,
           order_stage=None) -> dict:
    """One training phase (``training.train_stage``), or its finished checkpoint with ``resume``."""
    from .checkpoint import load_checkpoint, load_into
    from .training import train_stage

    final = Path(out_dir) / f"{name}.pt"
    if resume and final.exists():
        ck = load_checkpoint(final)
        if ck.get("done"):
            load_into(model, ck, cfg, final)
            return {"steps": ck["step"], "seconds": 0.0, "history": ck["history"], "resumed": True,
                    "checkpoint": str(final)}
    r = train_stage(model, ds, data.collate, cfg, setting=setting, stage=stage, steps=steps, out_dir=out_dir,
                    device=device, resume=resume, progress=progress, name=name, order_stage=order_stage)
    return {"steps": r.steps, "seconds": round(r.seconds, 1), "history": r.history,
            "stopped_early": r.stopped_early, "checkpoint": r.checkpoint}


def _evaluate(model, data: Data, cfg, work_dir, *, device, official: bool, mode: str = "pred") -> dict:
    """Lite-grid metrics, official-grid metrics and depth AbsRel of ``model`` in a fusion mode."""
    from .inference import evaluate_both, evaluate_model, fusion_mode

    t0 = time.perf_counter()
    ctx = fusion_mode(model, mode) if mode != "pred" else contextlib.nullcontext()
    with ctx:
        if official:                          # one forward a frame for both grids
            lite, off = evaluate_both(model, data.ssc_val, data.collate, cfg, work_dir, device=device)
        else:
            lite, off = evaluate_model(model, data.ssc_val, data.collate, cfg, device=device), None
    return {"metrics": lite, "official": off, "eval_seconds": round(time.perf_counter() - t0, 1)}


def run_seed(cfg: Config, seed: int, data: Data, out_dir, *, arms=ARMS, device="cpu", resume: bool = False,
             progress: bool = True, official: bool = True) -> dict:
    """The protocol (module docstring) for one seed. Returns {"stage1": record, arm: record}.

    A record holds the arm's phases (steps, seconds, loss history), ``start_sha256`` (EDD +
    U-Net at its start), ``metrics`` (lite grid, ``evaluate_model``), ``official``
    (256 x 256 x 32, ``official_scores``, or None), ``detection`` ({"after_stage2",
    "after_stage3"} for I and II) and ``depth`` (``depth_absrel``)."""
    import torch

    from .checkpoint import load_checkpoint
    from .inference import depth_absrel, evaluate_detection
    from .model.ocsop import build_model
    from .runtime import seed_everything
    from .training import load_shared

    arms = expand_arms(arms)
    device = torch.device(device) if isinstance(device, str) else device
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=seed))
    out_dir = Path(out_dir)
    edd_arms = [a for a in arms if a not in DIAGNOSTIC_MODE and a != "IV"]
    needs_det = [a for a in arms if a in ("I", "II")]
    if needs_det and data.det_train is None:
        raise UserError(f"arms {needs_det} need training frames with 3D boxes (label_2/ or a KITTI-object root)")
    steps = arm_steps(cfg, len(data.ssc_train), len(data.det_train) if data.det_train is not None else 0)
    common = dict(device=device, resume=resume, progress=progress)
    records: dict[str, dict] = {}

    def depth_of(model):
        return depth_absrel(model, data.ssc_val, data.collate, cfg, device=device)

    if edd_arms:                                              # stage 1, once: EDD + U-Net (a setting-III model)
        seed_everything(seed)
        m1 = build_model(cfg, "III", seed=seed).to(device)
        init_sha = weights_sha256(m1)
        unet_init = weights_sha256(m1, ("unet.",))
        ph = _phase(m1, data.ssc_train, data, cfg, setting="III", stage=1, steps=steps["stage1"]["stage1"],
                    out_dir=out_dir / "stage1", name="stage1", **common)
        records["stage1"] = {"arm": "stage1", "setting": "III", "seed": seed, "phases": {"stage1": ph},
                             "init_sha256": init_sha, "unet_init_sha256": unet_init,
                             "sha256": weights_sha256(m1), "depth": depth_of(m1)}
        stage1_ck = load_checkpoint(out_dir / "stage1" / "stage1.pt")
        del m1

    for arm in arms:
        if arm in DIAGNOSTIC_MODE:
            continue
        setting = ARM_SETTING[arm]
        arm_dir = out_dir / arm.replace(" (=", "_").replace(")", "").replace(" ", "_")
        seed_everything(seed)                                 # each arm starts from the same global RNG state
        model = build_model(cfg, setting, seed=seed).to(device)
        rec = {"arm": arm, "setting": setting, "seed": seed, "phases": {}, "detection": {}}
        if arm == "IV":
            rec["unet_init_sha256"] = weights_sha256(model, ("unet.",))
            rec["phases"]["stage1"] = _phase(model, data.ssc_train, data, cfg, setting="IV", stage=1,
                                             steps=steps["IV"]["stage1"], out_dir=arm_dir, name="stage1", **common)
        else:
            kept = load_shared(model, stage1_ck, cfg, out_dir / "stage1" / "stage1.pt")
            rec["start_sha256"] = weights_sha256(model)
            rec["object_branch_start_sha256"] = weights_sha256(model, ("detector.", "fusion.")) if kept else None
            if setting == "III":
                rec["phases"]["continue"] = _phase(model, data.ssc_train, data, cfg, setting="III", stage=1,
                                                   steps=steps[arm]["continue"], out_dir=arm_dir, name="continue",
                                                   order_stage=3, **common)
            else:
                rec["phases"]["stage2"] = _phase(model, data.det_train, data, cfg, setting=setting, stage=2,
                                                 steps=steps[arm]["stage2"], out_dir=arm_dir, name="stage2", **common)
                rec["detection"]["after_stage2"] = evaluate_detection(model, data.ssc_val, data.collate, cfg,
                                                                      device=device)
                rec["phases"]["stage3"] = _phase(model, data.ssc_train, data, cfg, setting=setting, stage=3,
                                                 steps=steps[arm]["stage3"], out_dir=arm_dir, name="stage3", **common)
                rec["detection"]["after_stage3"] = evaluate_detection(model, data.ssc_val, data.collate, cfg,
                                                                      device=device)
        rec["train_seconds"] = round(sum(p["seconds"] for p in rec["phases"].values()), 1)
        rec["checkpoint"] = rec["phases"][list(rec["phases"])[-1]]["checkpoint"]
        rec.update(_evaluate(model, data, cfg, arm_dir, device=device, official=official))
        rec["depth"] = depth_of(model)
        records[arm] = rec
        if arm == "I":
            for diag, mode in DIAGNOSTIC_MODE.items():
                if diag not in arms:
                    continue
                drec = {"arm": diag, "setting": "I", "seed": seed, "phases": {}, "fusion_mode": mode,
                        "start_sha256": rec["start_sha256"], "checkpoint": rec["checkpoint"],
                        "detection": rec["detection"], "depth": rec["depth"], "train_seconds": 0.0}
                drec.update(_evaluate(model, data, cfg, arm_dir / mode, device=device, official=official, mode=mode))
                records[diag] = drec
        del model
    return records


# --------------------------------------------------------------------------- records -> JSON
def _block(m: dict | None) -> dict | None:
    keep = ("iou", "precision", "recall", "miou", "miou_obj", "miou_bg", "per_class")
    return None if m is None else {k: m[k] for k in keep}


def _loss_tail(history: list, n: int = 10) -> dict:
    """Mean of every loss term over the last ``n`` steps of a phase."""
    if not history:
        return {}
    tail = history[-n:]
    return {k: round(sum(h[k] for h in tail) / len(tail), 4) for k in tail[0] if k != "step"}


def flat_record(rec: dict) -> dict:
    """One arm of one seed as JSON: lite-grid and official-grid blocks (whole volume and
    FoV), detection summaries, depth AbsRel, steps, seconds and the weight fingerprints."""
    from .evaluation import to_jsonable

    out = {k: rec.get(k) for k in ("arm", "setting", "seed", "fusion_mode", "start_sha256", "init_sha256",
                                   "unet_init_sha256", "object_branch_start_sha256", "train_seconds", "eval_seconds")
           if k in rec}
    out["phases"] = {p: {"steps": v["steps"], "seconds": v["seconds"], "loss_last10": _loss_tail(v["history"])}
                     for p, v in rec.get("phases", {}).items()}
    m = rec.get("metrics")
    if m is not None:
        out["lite"] = {"grid": "lite output grid (labels downsampled)", "all": _block(m["all"]),
                       "fov": _block(m.get("fov"))}
    off = rec.get("official")
    if off is not None:
        out["official"] = {"grid": off.get("grid"), "all": _block(off["all"]), "fov": _block(off.get("fov")),
                           "n_frames": off.get("n_frames")}
    out["detection"] = {k: detection_summary(v) for k, v in (rec.get("detection") or {}).items()}
    if rec.get("depth") is not None:
        out["depth"] = rec["depth"]
    return to_jsonable(out)


def detection_summary(det: dict | None) -> dict | None:
    """candidate recall, Car BEV AP at the loose threshold, BEV mAP (loose) of a detection result."""
    if det is None:
        return None
    car_loose = det["thresholds"]["Car"][1] if "Car" in det["thresholds"] else None
    car = det["ap"]["bev"]["Car"][f"{car_loose:.2f}"] if car_loose is not None else None
    return {"candidate_recall": det["candidate_recall"], "car_bev_ap_loose": car,
            "bev_map_loose": det["map"]["bev@loose"], "n_gt": det["n_gt"]}


def command_line() -> str:
    """The command as typed (``python -m ocsop_lite ...``), absolute paths made relative to
    the working directory (no machine path in a shipped file)."""
    args = []
    for a in sys.argv[1:]:
        if os.path.isabs(a):
            a = os.path.relpath(a)
        args.append(shlex.quote(a))
    return "python -m ocsop_lite " + " ".join(args)


# --------------------------------------------------------------------------- ablation
def ablation(cfg: Config, data_dir, out_dir, *, arms=ARMS, seeds=(0,), device="cpu", progress: bool = True,
             resume: bool = False, stream: bool = False, official: bool = True, command: str | None = None) -> dict:
    """The protocol for every seed; writes ``OUT/ablation.json`` (after every seed) and
    ``OUT/table2.md``, the two files to publish; checkpoints go to ``OUT/runs/seed{S}/``.
    Returns {seed: records}."""
    from .data.dataset import collate
    from .report import ablation_markdown

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    arms = expand_arms(arms)
    cfg = stream_workers(cfg, stream)                   # as the demo: the stream's scenes off the training process
    disk_ssc, disk_det, ssc_val = datasets(cfg, data_dir, train=not stream)
    results: dict[int, dict] = {}
    for seed in seeds:
        ssc, det = training_sets(cfg, seed, disk_ssc, disk_det, stream=stream)
        data = Data(ssc, det, ssc_val, collate)
        results[seed] = run_seed(cfg, seed, data, out_dir / "runs" / f"seed{seed}", arms=arms, device=device,
                                 resume=resume, progress=progress, official=official)
        doc = ablation_json(cfg, results, arms=arms, wall=time.perf_counter() - t0, command=command,
                            stream=stream, data=data, complete=seed == seeds[-1])
        atomic_write_text(out_dir / "ablation.json", json.dumps(doc, indent=1))
    atomic_write_text(out_dir / "table2.md", ablation_markdown(doc))
    return results


def ablation_json(cfg: Config, results: dict, *, arms, wall: float, command: str | None, stream: bool,
                  data: Data, complete: bool = True) -> dict:
    """The ablation's JSON document: how it ran, and per arm the list of per-seed records."""
    from .evaluation import to_jsonable

    seeds = list(results)
    return to_jsonable({
        "command": command or command_line(),
        "wall_seconds": round(wall, 1),
        "complete": complete,
        "preset": cfg.preset,
        "lite_grid": {"dims": list(cfg.grid.dims), "voxel_size": cfg.grid.voxel_size},
        "official_grid": {"dims": [256, 256, 32], "voxel_size": 0.2,
                          "how": "write_prediction_tree -> prediction_tree.evaluate_tree (full-resolution labels)"},
        "seeds": seeds,
        "arms": list(arms),
        "steps": arm_steps(cfg, len(data.ssc_train), len(data.det_train) if data.det_train is not None else 0),
        "lr_rule": LR_RULE,
        "train_data": "stream (synthetic world, on the fly)" if stream else "on-disk training frames",
        "train_frames": stream_frames_label(cfg) if stream else len(data.ssc_train), "val_frames": len(data.ssc_val),
        "choices": {"loss.det_stage3": cfg.loss.det_stage3, "fusion.gt_mix_prob": cfg.fusion.gt_mix_prob,
                    "fusion.gt_jitter": list(cfg.fusion.gt_jitter)},
        "stage1": [flat_record(results[s]["stage1"]) for s in seeds if "stage1" in results[s]],
        "records": {a: [flat_record(results[s][a]) for s in seeds if a in results[s]] for a in arms},
    })


MERGE_SAME = ("preset", "lite_grid", "official_grid", "arms", "steps", "lr_rule", "train_data", "train_frames",
              "val_frames", "choices")


def merge_ablations(run_dirs, out_dir) -> dict:
    """Combine the ``ablation.json`` of finished runs over disjoint seeds (for example one process
    per seed, ``--first-seed``) into ``OUT/ablation.json`` and ``OUT/table2.md``. The runs must
    agree on everything but the seeds (``MERGE_SAME``); the merged wall time is the longest
    run's (they ran side by side), and every run's command and wall time are kept."""
    from .report import ablation_markdown

    docs = []
    for d in run_dirs:
        path = Path(d) / "ablation.json"
        if not path.exists():
            raise UserError(f"--merge {d}: no ablation.json there")
        doc = json.loads(path.read_text())
        if not doc.get("complete", False):
            raise UserError(f"{path}: this run has not finished every seed (complete: false)")
        docs.append((path, doc))
    first_path, first = docs[0]
    seen: dict[int, Path] = {}
    for path, doc in docs:
        for k in MERGE_SAME:
            if doc.get(k) != first.get(k):
                raise UserError(f"{path}: {k} differs from {first_path} ({doc.get(k)!r} vs {first.get(k)!r})")
        for s in doc["seeds"]:
            if s in seen:
                raise UserError(f"{path}: seed {s} is also in {seen[s]}")
            seen[s] = path
    order = sorted(range(len(docs)), key=lambda i: min(docs[i][1]["seeds"]))
    docs = [docs[i] for i in order]
    merged = {k: first[k] for k in MERGE_SAME}
    merged.update({
        "command": " ; ".join(doc["command"] for _, doc in docs) + " ; python -m ocsop_lite ablation --merge ...",
        "wall_seconds": max(doc["wall_seconds"] for _, doc in docs),
        "runs": [{"command": doc["command"], "seeds": doc["seeds"], "wall_seconds": doc["wall_seconds"]}
                 for _, doc in docs],
        "complete": True,
        "seeds": [s for _, doc in docs for s in doc["seeds"]],
        "stage1": [r for _, doc in docs for r in doc["stage1"]],
        "records": {a: [r for _, doc in docs for r in doc["records"].get(a, [])] for a in first["arms"]},
    })
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "ablation.json", json.dumps(merged, indent=1))
    atomic_write_text(out_dir / "table2.md", ablation_markdown(merged))
    return merged


# --------------------------------------------------------------------------- demo
DEMO_TRAIN_FRAMES = 96      # synthetic training frames (sequences 00-07)
DEMO_VAL_FRAMES = 16        # validation frames (sequence 08)


def demo(out_dir, *, cfg: Config, device="cpu", seed: int = 0, progress: bool = True,
         frames: int = DEMO_TRAIN_FRAMES, val_frames: int = DEMO_VAL_FRAMES, data_dir=None,
         stream: bool | None = None, arms=DEMO_ARMS, official: bool = True) -> dict:
    """The main job: data -> stage 1 once -> arms I, III (=SSC) and the diagnostics
    I (no fusion), I (GT boxes) -> report. ``stream`` (default: on when the synthetic world's
    stream exists, ``stream_available``) trains on frames made on the fly in a worker process
    (``train.num_workers`` at least 1), each scene used ``train.stream_reuse`` times (lite: 1; the
    detection stream ``train.det_stream_reuse``, lite: 2);
    then only the ``val_frames`` validation frames are written."""
    from .checkpoint import export_weights, model_from_checkpoint
    from .data.dataset import collate
    from .evaluation import to_jsonable
    from .report import loss_curves, per_class_bars, qualitative, slug, write_report

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if stream is None:
        stream = stream_available()
    if data_dir is not None:                  # the user's data set, used as it is
        data_dir = Path(data_dir)
    else:                                     # streaming: only the validation frames go to disk
        data_dir = ensure_data(out_dir / "data", frames=0 if stream else frames, val_frames=val_frames, seed=seed,
                               progress=progress)
    t_data = time.perf_counter() - t0
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=seed))
    cfg = stream_workers(cfg, stream)
    disk_ssc, disk_det, ssc_val = datasets(cfg, data_dir, train=not stream)
    ssc, det = training_sets(cfg, seed, disk_ssc, disk_det, stream=stream)
    data = Data(ssc, det, ssc_val, collate)
    records = run_seed(cfg, seed, data, out_dir / "runs", arms=arms, device=device, progress=progress,
                       official=official)
    t_train = time.perf_counter() - t0 - t_data
    arms_run = [a for a in records if a != "stage1"]
    metrics = {a: flat_record(records[a]) for a in records}
    atomic_write_text(out_dir / "metrics.json", json.dumps(to_jsonable(metrics), indent=1))
    figures = []
    per_class_bars({a: records[a]["metrics"]["all"] for a in arms_run}, out_dir / "per_class_iou.png",
                   grid=f"lite grid {'x'.join(map(str, cfg.grid.dims))}")
    figures.append("per_class_iou.png")
    loss_curves({f"{a} {k}": v["history"] for a, r in records.items() for k, v in r.get("phases", {}).items()},
                out_dir / "loss_curves.png")
    figures.append("loss_curves.png")
    shown = [a for a in ("III (=total)", "III (=SSC)") if a in records][:1] + (["I"] if "I" in records else [])
    for a in shown:                           # weights + config, no optimiser: small enough to ship
        export_weights(records[a]["checkpoint"], out_dir / f"model_{slug(a)}.pt")
    models = {a: model_from_checkpoint(out_dir / f"model_{slug(a)}.pt", device=device)[0] for a in shown}
    figures += qualitative(models, ssc_val, collate, cfg, out_dir, device=device)
    timings = {"data": round(t_data, 1), "train_and_eval": round(t_train, 1),
               "total": round(time.perf_counter() - t0, 1)}
    info = {"root": os.path.relpath(data_dir, out_dir),     # relative to the run folder: no machine path in a report
            "train": "stream (synthetic world, on the fly)" if stream else "on-disk frames",
            "train_frames": stream_frames_label(cfg) if stream else len(ssc), "val_frames": len(ssc_val),
            "detection_frames": len(det) if det is not None else 0}
    write_report(out_dir, records, cfg, data_info=info, figures=figures, timings=timings,
                 steps=arm_steps(cfg, len(ssc), len(det) if det is not None else 0))
    return {"metrics": metrics, "timings": timings, "report": str(out_dir / "report.md")}


__all__ = ["ARMS", "DEMO_ARMS", "SETTINGS", "LR_RULE", "run_seed", "ablation", "merge_ablations", "demo", "datasets", "ensure_data",
           "training_sets", "stream_available", "weights_sha256", "arm_steps", "setting_steps", "flat_record"]
