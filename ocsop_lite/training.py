"""Progressive multi-task training: the paper's three stages (Sec. III-D), one plain loop.

The paper says:
  Stage 1 (5 epochs): detection branch off; train the feature-lifting backbone (EDD +
      lifting) and the 3D completion U-Net.
  Stage 2 (10 epochs): remove the U-Net, load the pre-trained backbone, add the detection
      head; positive and negative boxes both feed the loss. The detection branch is
      trained on KITTI 3D object (train split of Chen et al.).
  Stage 3 (10 epochs): freeze the detection head, apply NMS (objectness > 0.2, IoU 0.7) to
      select boxes, fuse them into the U-Net latent, fine-tune jointly.
  Optimiser and learning rate are not given; MonoScene uses AdamW, lr 1e-4, wd 1e-4.

We chose, because the paper is silent:
  * In stage 2 the backbone is trained together with the head (the paper's "integrate the
    detection head" with the backbone loaded, not frozen): the detector needs object cues
    the SSC loss alone does not put into F3D. The U-Net is not run, so its weights stay
    exactly as stage 1 left them.
  * Stage 3 trains everything except the detection head (requires_grad False and eval mode,
    a visible line in ``configure_stage``); the depth loss stays on, and so does the
    detection loss (``cfg.loss.det_stage3``, default 1): its gradient reaches the backbone
    through the frozen head, so the boxes the fusion reads stay current while stage 3 moves
    F3D (with the SSC loss alone, 30 stage-3 steps changed F3D by 66 % and the detection
    loss rose; issue 11). Batches without boxes skip that term. The fusion also sees
    jittered ground-truth boxes during stage-3 training (``cfg.fusion.gt_mix_prob``,
    model/ocsop.py).
  * Budgets are counted in optimiser steps (``TrainConfig.steps``), which makes runs
    reproducible and resumable to the same result; at ``full`` the steps default to the
    paper's epochs times the data-set size. ``--minutes`` caps wall-clock on top (a run that
    hits the cap stops early, saves its checkpoint and says so).
  * lite: lr 1e-3 (AdamW, wd 1e-4) instead of MonoScene's 1e-4, because a lite run has a
    few hundred CPU steps, not 25 epochs of SemanticKITTI. Each stage warms up linearly over
    its first 5 % of steps and decays the rate to 0 with a cosine (``lr_at``): on the demo
    data, setting III reached validation mIoU 8.07 after 600 steps with it and 4.34 with
    a constant rate (one seed each; docs/choices.md); a peak of 2e-3 helps the depth and
    setting III but hurts I's detector (docs/chain.md), so 1e-3 stays. The rule is per phase: a stage, or an
    arm's continuation from a checkpoint (experiments.py), runs its own warm-up + cosine over
    its own steps, with the same peak rate.
  * One checkpoint per stage (``stage{1,2,3}.pt``) plus ``last.pt`` written every
    ``ckpt_every`` steps inside a stage; all atomic (temp + rename). A checkpoint holds the
    weights, the optimiser, the config, the setting, the stage, the step, the RNG states
    and the loss history; ``--resume`` continues from ``last.pt`` to the same weights an
    uninterrupted run reaches (tests/test_training.py).
  * A non-finite loss stops the run with the step number; the last good checkpoint stays.
  * Augmentation (the paper names none): MonoScene's left-right flip with probability
    ``cfg.train.flip`` (0.5) of every training frame, applied to the batch before the
    forward (``data/augment.py``: image, depth, labels, projection and boxes mirrored
    together); the draw depends only on (seed, data-order stage, step), so a resumed run and
    two arms that share a data order flip the same frames.
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader

from . import threads
from .checkpoint import load_checkpoint, load_into, restore_rng, save_checkpoint
from .config import Config
from .config import setting as setting_spec
from .data.augment import augment_batch
from .errors import UserError
from .runtime import autocast, move_batch, resolve_device, seed_everything, unwrap

STAGE_NAMES = {1: "backbone + U-Net", 2: "backbone + detection head", 3: "joint, detector frozen"}


class TrainingError(UserError):
    """Training cannot continue (non-finite loss, bad checkpoint, config mismatch)."""


# --------------------------------------------------------------------------- stages
def stage_uses(setting: str, stage: int) -> bool:
    """Which (setting, stage) pairs exist: stages 2 and 3 need a detection branch."""
    return stage == 1 or setting_spec(setting).detection


def configure_stage(model: torch.nn.Module, stage: int, train_backbone: bool = True) -> list[torch.nn.Parameter]:
    """Set requires_grad / train-eval modes for a stage; return the parameters to optimise.

    ``train_backbone=False`` freezes the backbone (EDD) in stage 2 (cfg.train.stage2_backbone)."""
    core = unwrap(model)
    model.train()
    for p in core.parameters():
        p.requires_grad_(True)
    if stage == 3 and getattr(core, "detector", None) is not None:
        core.detector.requires_grad_(False)      # the paper: freeze the detection head
        core.detector.eval()                      # ... and its normalisation statistics
    if stage == 2 and not train_backbone:
        for name in ("edd", "pl_stem"):           # stage 2 on a frozen, pre-trained backbone
            part = getattr(core, name, None)
            if part is not None:
                part.requires_grad_(False)
                part.eval()
    params = [p for p in core.parameters() if p.requires_grad]
    return params


def stage_loss(out: dict, batch: dict, cfg: Config, stage: int, *, detector=None) -> dict[str, torch.Tensor]:
    """The named, weighted loss terms of one stage (weights from cfg.loss); 'total' is their sum.

    Stages 1 and 3: the SSC terms (CE, sem_scal, geo_scal) and the depth term.
    Stage 2: the detection terms (L_obj, L_reg, L_cls and the heatmap term) and the depth
    term, which keeps the depth decoder supervised while the backbone trains with the head.
    Stage 3 adds the detection terms times ``cfg.loss.det_stage3`` when the model output has
    ``det`` and the batch has boxes (the head is frozen by ``configure_stage``; the gradient
    trains the backbone only).
    ``detector`` (stages 2, 3): the model's ``BEVDetector``; its ``loss`` uses the BEV geometry
    (origin, cell size, reference height) the detector itself holds.
    """
    from . import losses

    terms: dict[str, torch.Tensor] = {}
    if stage in (1, 3):
        terms.update(losses.ssc_losses(out, batch, cfg))
    if stage == 2:
        if cfg.loss.depth and "depth_logits" in out and bool(torch.as_tensor(batch.get("has_depth", False)).any()):
            e = cfg.edd
            terms["depth"] = cfg.loss.depth * losses.depth_loss(out["depth_logits"], batch["depth"], d_min=e.depth_min,
                                                                 d_max=e.depth_max, spacing=e.depth_spacing)
    det_weight = 1.0 if stage == 2 else (cfg.loss.det_stage3 if stage == 3 and "det" in out and "boxes" in batch else 0.0)
    if det_weight:
        if detector is None:
            raise ValueError(f"stage_loss(stage={stage}) needs detector= (the model's BEVDetector)")
        det = detector.loss(out["det"], batch["boxes"], batch["box_labels"], pos_radius=cfg.det.pos_radius,
                            neg_radius=cfg.det.neg_radius, reg_weights=cfg.loss.reg_weights,
                            heatmap_min_sigma=cfg.det.heatmap_min_sigma)
        for k, v in det.items():                 # det_obj, det_reg, det_cls, det_heatmap
            terms[k] = det_weight * getattr(cfg.loss, k) * v
    terms["total"] = sum(terms.values())
    return terms


def lr_at(step: int, steps: int, cfg: Config) -> float:
    """Learning rate of ``step`` (0-based) in a stage of ``steps``: linear warm-up over the
    first ``warmup`` fraction, then cosine decay to 0 (``schedule="cosine"``), or constant.
    Stateless, so a resumed run gets exactly the rates an uninterrupted one gets."""
    t = cfg.train
    if t.schedule == "constant" or steps <= 1:
        return t.lr
    warm = int(round(t.warmup * steps))
    if step < warm:
        return t.lr * (step + 1) / warm
    progress = (step - warm) / max(1, steps - warm)
    return t.lr * 0.5 * (1.0 + math.cos(math.pi * progress))


# --------------------------------------------------------------------------- data order
def epoch_order(n: int, seed: int, stage: int, epoch: int, rank: int = 0, world: int = 1) -> list[int]:
    """Deterministic shuffled order of one epoch (this rank's share), reproducible on resume."""
    g = torch.Generator().manual_seed(seed * 1000 + stage * 100 + epoch)
    perm = torch.randperm(n, generator=g).tolist()
    return perm[rank::world]


class EpochBatchSampler:
    """Index batches of steps ``start_step``, ``start_step + 1``, ... (forever) of a map-style
    data set of ``n`` frames: a step's batch is its slice of its epoch's order (``epoch_order``),
    this rank's share; a DataLoader ``batch_sampler``."""

    def __init__(self, n: int, batch_size: int, seed: int, stage: int, start_step: int, rank: int = 0, world: int = 1):
        self.n, self.batch_size, self.seed, self.stage = n, batch_size, seed, stage
        self.start_step, self.rank, self.world = start_step, rank, world
        self.per_epoch = max(1, len(range(rank, n, world)) // batch_size)

    def __iter__(self) -> Iterator[list[int]]:
        step, epoch, order = self.start_step, None, []
        while True:
            e, within = divmod(step, self.per_epoch)
            if e != epoch:
                epoch, order = e, epoch_order(self.n, self.seed, self.stage, e, self.rank, self.world)
            yield order[within * self.batch_size:(within + 1) * self.batch_size]
            step += 1


# Batches a stream's worker may hold ready.  A stream that reuses its scenes (lite: each twice
# in a block of 16 new ones, in a shuffled order) needs a new scene at almost every step at the
# start of a block and almost none at its end; with PyTorch's default depth of 2 the worker
# idles through the reused stretch and the step waits for it through the new one.  Measured
# (lite stage 1, one training thread, one worker, reuse 2, 48 steps, mean ms per step, two
# runs each): depth 2: 742 / 755, 8: 585, 16: 570 / 580, 32: 615.  We chose 16 (a block's new
# scenes); a lite batch is 3.2 MB, so 16 hold about 52 MB per worker.
STREAM_PREFETCH = 16


def batches(dataset, batch_size: int, seed: int, stage: int, start_step: int, collate,
            rank: int = 0, world: int = 1, num_workers: int = 0,
            pin_memory: bool | None = None) -> Iterator[tuple[int, dict]]:
    """Yield (step, batch) forever, starting at ``start_step``, from one DataLoader.

    * A map-style data set (on-disk frames): epochs reshuffle deterministically
      (``epoch_order``, ``EpochBatchSampler``); a step's batch depends on (seed, stage, step).
    * A stream with ``step_batches`` (``data.synthetic.stream.SyntheticStream``): a step's
      batch is the stream's own function of (stage, step, rank) (new scenes unless it reuses them).
    * Any other ``IterableDataset``: its batches in the order it yields them; a resumed run
      skips (reads and drops) the first ``start_step`` batches.

    ``num_workers`` > 0 (cfg.train.num_workers): that many DataLoader worker processes load or
    generate the next batches (``STREAM_PREFETCH`` ahead per worker for a stream, two for
    on-disk frames) while the caller trains on this one; the batches are the same as in-process
    loading, in the same order.  ``pin_memory`` (default:
    when CUDA is available) page-locks them so ``move_batch``'s non-blocking copies overlap.
    The workers' seeds come from a generator of (seed, stage, start_step), not the global RNG.
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 0:
        raise ValueError(f"num_workers (train.num_workers) must be an integer >= 0, got {num_workers!r}")
    pin = torch.cuda.is_available() if pin_memory is None else bool(pin_memory)
    gen = torch.Generator().manual_seed((seed * 1000 + stage * 100) * 100_003 + start_step)
    stream = hasattr(dataset, "step_batches")
    opts = dict(num_workers=num_workers, pin_memory=pin, generator=gen,
                prefetch_factor=(STREAM_PREFETCH if stream else 2) if num_workers else None,
                worker_init_fn=threads.worker_init if num_workers else None)   # one native thread a worker
    if stream:
        source = dataset.step_batches(batch_size, collate, stage=stage, start_step=start_step, rank=rank, world=world)
        expect = start_step
        for step, b in DataLoader(source, batch_size=None, **opts):
            if step != expect:                       # the stream's workers must hand steps back in order
                raise RuntimeError(f"streamed batch of step {step} arrived where step {expect} was due")
            yield step, b
            expect += 1
    elif isinstance(dataset, torch.utils.data.IterableDataset):
        if world > 1:
            raise UserError("an IterableDataset without step_batches cannot be split across ranks; "
                            "shard it per rank or use data.synthetic.stream.SyntheticStream")
        step = -1
        for step, b in enumerate(DataLoader(dataset, batch_size=batch_size, collate_fn=collate, **opts)):
            if step >= start_step:
                yield step, b
        raise UserError(f"the streaming training set ended after {step + 1} batches (a step budget needs more)")
    else:
        n = len(dataset)
        if n == 0:
            raise UserError("the training set is empty")
        sampler = EpochBatchSampler(n, batch_size, seed, stage, start_step, rank, world)
        yield from enumerate(DataLoader(dataset, batch_sampler=sampler, collate_fn=collate, **opts), start_step)


# --------------------------------------------------------------------------- the loop
@dataclasses.dataclass
class StageResult:
    stage: int
    steps: int
    seconds: float
    history: list
    stopped_early: bool
    checkpoint: str


def optimiser(cfg: Config, params) -> torch.optim.AdamW:
    """The training optimiser: AdamW at ``cfg.train.lr`` and ``cfg.train.weight_decay`` (the
    benchmarks build the same one).

    ``foreach=True`` (our choice; on CPU tensors PyTorch's default is the per-parameter loop):
    the same element-wise arithmetic in the same order, applied to lists of tensors, so the
    weights are bit for bit those of the loop (tests/test_training.py checks it) while a lite
    step of the optimiser takes 7 ms instead of 19 (AMD EPYC, one thread, setting I's 268
    parameter tensors; docs/benchmarks.md). ``fused=True`` would take 2 ms but rounds
    differently (2e-8 after 23 steps), so every stored training output would change."""
    return torch.optim.AdamW(params, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay, foreach=True)


def train_stage(model, dataset, collate, cfg: Config, *, setting: str, stage: int, steps: int,
                out_dir, device: torch.device, resume: bool = False, minutes: float | None = None,
                ckpt_every: int = 50, log_every: int = 10, progress: bool = True,
                rank: int = 0, world: int = 1, on_step: Callable | None = None,
                wrap: Callable | None = None, name: str | None = None,
                order_stage: int | None = None) -> StageResult:
    """Run one stage for ``steps`` optimiser steps. Writes ``{name}.pt`` (default
    ``stage{stage}.pt``) at the end.

    ``model`` is the bare module; ``wrap`` (e.g. DistributedDataParallel) is applied after
    the stage's requires_grad flags are set, because DDP records them when it is built.
    ``order_stage`` (default ``stage``): whose data order to draw (``batches``); an arm that
    continues stage 1's SSC training where setting I runs stage 3 passes 3, so both see the
    same frames in the same order.
    """
    from tqdm.auto import tqdm

    out_dir = Path(out_dir)
    core = unwrap(model)
    params = configure_stage(core, stage, train_backbone=cfg.train.stage2_backbone)
    if wrap is not None:
        model = wrap(core)
    opt = optimiser(cfg, params)
    start, history = 0, []
    last = out_dir / "last.pt"
    if resume and last.exists():
        ck = load_checkpoint(last)
        if ck["stage"] == stage and not ck["done"]:
            load_into(model, ck, cfg, last)
            opt.load_state_dict(ck["optimizer"])
            start, history = ck["step"], ck["history"]
            restore_rng(ck["rng"])
    # torch.compile (optional, cfg.train.compile): measured on the lite stage-1 step it costs
    # minutes of compilation on a 2-core CPU before the first step, more than a demo's whole
    # budget (docs/benchmarks.md), so it is off by default
    fwd = torch.compile(model) if cfg.train.compile else model
    t0 = time.perf_counter()
    stopped = False
    bar = tqdm(total=steps, initial=start, desc=f"stage {stage} ({STAGE_NAMES[stage]})",
               disable=not progress or rank != 0, dynamic_ncols=True, leave=True)
    step = start
    if start < steps:
        for step, batch in batches(dataset, cfg.train.batch_size, cfg.train.seed, order_stage or stage, start,
                                   collate, rank, world, cfg.train.num_workers):
            if cfg.train.flip:                # image, voxels and boxes mirrored together (data/augment.py)
                batch = augment_batch(batch, cfg, np.random.default_rng([cfg.train.seed, order_stage or stage, step]))
            batch = move_batch(batch, device)
            with autocast(device, cfg.train.bf16):
                out = fwd(batch, stage=stage)
                terms = stage_loss(out, batch, cfg, stage, detector=core.detector)
            loss = terms["total"]
            if not torch.isfinite(loss):
                bad = {k: float(v.detach()) for k, v in terms.items()}
                raise TrainingError(f"stage {stage}: non-finite loss at step {step} ({bad}); "
                                    f"the last good checkpoint is {last if last.exists() else 'none'}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.train.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
            for group in opt.param_groups:
                group["lr"] = lr_at(step, steps, cfg)
            opt.step()
            rec = {"step": step, **{k: round(float(v.detach()), 5) for k, v in terms.items()}}
            history.append(rec)
            if on_step:
                on_step(rec)
            bar.update(1)
            if step % log_every == 0:
                bar.set_postfix({k: f"{v:.3f}" for k, v in rec.items() if k != "step"}, refresh=False)
            done_steps = step + 1
            if rank == 0 and done_steps % ckpt_every == 0 and done_steps < steps:
                save_checkpoint(last, model=model, optimizer=opt, cfg=cfg, setting=setting, stage=stage,
                                step=done_steps, done=False, history=history)
            if done_steps >= steps:
                break
            if minutes is not None and time.perf_counter() - t0 > minutes * 60:
                stopped = True
                break
        step = done_steps
    bar.close()
    final = out_dir / f"{name or f'stage{stage}'}.pt"
    if rank == 0:
        save_checkpoint(final, model=model, optimizer=opt, cfg=cfg, setting=setting, stage=stage,
                        step=step, done=True, history=history, extra={"stopped_early": stopped})
        save_checkpoint(last, model=model, optimizer=opt, cfg=cfg, setting=setting, stage=stage,
                        step=step, done=True, history=history)
    return StageResult(stage, step, time.perf_counter() - t0, history, stopped, str(final))


def load_shared(model: torch.nn.Module, ck: dict, cfg: Config, path="checkpoint") -> list[str]:
    """Load a checkpoint of another setting into ``model`` where they share modules: stage 1
    of setting III (EDD + U-Net) into a model of setting I or II, whose detector and fusion
    keep their (seeded) initial weights. Every module of the checkpoint must exist in the
    model with the same tensors; the model's modules the checkpoint lacks may only be the
    object branch's. Returns the names of the modules left as they were."""
    from .checkpoint import CheckpointError, structural_mismatch

    diffs = structural_mismatch(ck, cfg, path)               # det.* / fusion.* only where ck has those modules
    if diffs:
        raise CheckpointError(f"{path}: checkpoint was trained with another config: " + "; ".join(diffs))
    core = unwrap(model)
    own = {k.split(".")[0] for k in core.state_dict()}
    theirs = {k.split(".")[0] for k in ck["model"]}
    extra, missing = theirs - own, own - theirs
    if extra or not missing <= {"detector", "fusion"}:
        raise CheckpointError(f"{path}: modules {sorted(theirs)} (setting {ck.get('setting')}) do not fit the model of "
                              f"setting {getattr(core, 'setting', '?')} (modules {sorted(own)})")
    try:
        res = core.load_state_dict(ck["model"], strict=False)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the model of setting {getattr(core, 'setting', '?')}: {e}") from None
    bad = [k for k in res.missing_keys if k.split(".")[0] not in missing] + list(res.unexpected_keys)
    if bad:
        raise CheckpointError(f"{path}: weights do not fit the model (e.g. {bad[0]!r})")
    return sorted(missing)


def default_steps(cfg: Config, n_frames: int, stage: int) -> int:
    """Steps of a stage: cfg.train.steps when set, else the paper's epochs x frames / batch."""
    if cfg.train.steps is not None:
        return int(cfg.train.steps[stage - 1])
    return int(math.ceil(cfg.train.epochs[stage - 1] * n_frames / cfg.train.batch_size))


def train(cfg: Config, *, setting: str, ssc_dataset, det_dataset, collate, out_dir, stages=(1, 2, 3),
          device: torch.device | str = "cpu", resume: bool = False, minutes: float | None = None,
          progress: bool = True, rank: int = 0, world: int = 1, wrap: Callable | None = None) -> dict:
    """Train the stages of ``setting`` in order; returns {stage: StageResult}.

    ssc_dataset: SemanticKITTI frames (stages 1 and 3); det_dataset: frames with boxes
    (stage 2; KITTI object in the paper). ``wrap`` wraps the model (DDP).
    """
    from .model.ocsop import build_model

    device = resolve_device(device) if isinstance(device, str) else device
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(cfg.train.seed)
    model = build_model(cfg, setting=setting, seed=cfg.train.seed).to(device)
    results = {}
    budget_left = minutes
    loaded = False
    for stage in stages:
        if not stage_uses(setting, stage):
            continue
        if not loaded and not results:
            # a run that starts at a later stage (--stage 2, --stage 3) continues from the
            # newest earlier stage checkpoint in out_dir, as the paper's schedule requires
            earlier = [k for k in range(stage - 1, 0, -1) if (out_dir / f"stage{k}.pt").exists()]
            if earlier:
                load_into(model, load_checkpoint(out_dir / f"stage{earlier[0]}.pt"), cfg, out_dir / f"stage{earlier[0]}.pt")
            elif stage > 1 and stage_uses(setting, stage - 1):
                raise UserError(f"stage {stage} of setting {setting} starts from stage {stage - 1}'s weights, "
                                f"but {out_dir / f'stage{stage - 1}.pt'} does not exist (train --stage {stage - 1} first)")
            loaded = True
        final = out_dir / f"stage{stage}.pt"
        if resume and final.exists():
            ck = load_checkpoint(final)
            load_into(model, ck, cfg, final)
            results[stage] = StageResult(stage, ck["step"], 0.0, ck["history"], ck.get("stopped_early", False), str(final))
            continue
        ds = det_dataset if stage == 2 else ssc_dataset
        if ds is None:
            raise UserError(f"stage {stage} of setting {setting} needs a data set with "
                            f"{'3D boxes' if stage == 2 else 'voxel labels'}")
        steps = default_steps(cfg, len(ds), stage)
        share = None
        if budget_left is not None:
            todo = [s for s in stages if s >= stage and stage_uses(setting, s)]
            weights = {s: default_steps(cfg, 1, s) or 1 for s in todo}
            share = budget_left * weights[stage] / sum(weights.values())
        r = train_stage(model, ds, collate, cfg, setting=setting, stage=stage, steps=steps, out_dir=out_dir,
                        device=device, resume=resume, minutes=share, progress=progress, rank=rank, world=world,
                        wrap=wrap)
        if budget_left is not None:
            budget_left = max(0.0, budget_left - r.seconds / 60)
        results[stage] = r
    results["model"] = model
    return results
