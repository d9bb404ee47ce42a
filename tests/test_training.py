"""Three-stage training: smoke per stage, what is frozen when, resume == uninterrupted,
DDP (gloo, 2 processes), NaN stop, bad checkpoints, config mismatch, the train/predict CLI."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ocsop_lite.config import get_config, override
from ocsop_lite.data.dataset import SemanticKITTIDataset, collate
from ocsop_lite.model.ocsop import build_model
from ocsop_lite.checkpoint import CheckpointError, load_checkpoint, load_into, model_from_checkpoint
from ocsop_lite.training import TrainingError, configure_stage, train, train_stage

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "data_samples"


def lite(steps=(2, 2, 2), **train_kw):
    cfg = get_config("lite")
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=steps, **train_kw))


@pytest.fixture(scope="module")
def ssc_train():
    return SemanticKITTIDataset(SAMPLES / "semantic_kitti", get_config("lite"), split="train", cache=True)


def params_of(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def same(a: dict, b: dict, prefix: str) -> bool:
    keys = [k for k in a if k.startswith(prefix)]
    assert keys, prefix
    return all(torch.equal(a[k], b[k]) for k in keys)


def test_three_stages_freeze_what_the_paper_says(tmp_path, ssc_train):
    torch.set_num_threads(1)
    cfg = lite()
    res = train(cfg, setting="I", ssc_dataset=ssc_train, det_dataset=ssc_train, collate=collate,
                out_dir=tmp_path, progress=False)
    for s in (1, 2, 3):
        assert (tmp_path / f"stage{s}.pt").exists()
        assert res[s].steps == 2 and len(res[s].history) == 2
        assert all(torch.isfinite(torch.tensor(h["total"])) for h in res[s].history)
    assert "det_obj" in res[2].history[0] and "ce" not in res[2].history[0]
    # stage 3: SSC terms, and the detection terms keep training the backbone (loss.det_stage3)
    assert "ce" in res[3].history[0] and "det_heatmap" in res[3].history[0]
    ck = {s: load_checkpoint(tmp_path / f"stage{s}.pt")["model"] for s in (1, 2, 3)}
    # stage 2 runs no U-Net: its weights stay as stage 1 left them; the backbone moves
    assert same(ck[1], ck[2], "unet.")
    assert not same(ck[1], ck[2], "edd.")
    # stage 3 freezes the detection head (weights and BN/GN statistics) and trains the rest
    assert same(ck[2], ck[3], "detector.")
    assert not same(ck[2], ck[3], "unet.")
    assert not same(ck[2], ck[3], "fusion.")


def test_stage3_detection_loss_reaches_the_backbone_not_the_head(ssc_train):
    """Stage 3: the frozen head gets no gradient, the backbone gets the detection loss's
    (the boxes stay current as F3D moves); loss.det_stage3 = 0 is the paper's literal stage 3."""
    from ocsop_lite.training import stage_loss

    cfg = lite()
    model = build_model(cfg, "I")
    configure_stage(model, 3)
    batch = collate([ssc_train[0]])
    assert batch["boxes"][0].shape[0] > 0
    out = model(batch, stage=3)
    terms = stage_loss(out, batch, cfg, 3, detector=model.detector)
    assert {"ce", "sem_scal", "geo_scal", "depth", "det_obj", "det_reg", "det_cls", "det_heatmap"} <= set(terms)
    sum(terms[k] for k in ("det_obj", "det_reg", "det_cls", "det_heatmap")).backward()
    assert all(p.grad is None for p in model.detector.parameters())
    assert sum(p.grad.abs().sum().item() for p in model.edd.parameters() if p.grad is not None) > 0
    off = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, det_stage3=0.0))
    assert not any(k.startswith("det_") for k in stage_loss(out, batch, off, 3, detector=model.detector))
    no_boxes = {k: v for k, v in batch.items() if k not in ("boxes", "box_labels")}
    assert not any(k.startswith("det_") for k in stage_loss(out, no_boxes, cfg, 3, detector=model.detector))


def test_load_shared_puts_stage1_of_III_into_I(tmp_path, ssc_train):
    from ocsop_lite.training import load_shared

    cfg = lite((1, 0, 0))
    train(cfg, setting="III", ssc_dataset=ssc_train, det_dataset=None, collate=collate, out_dir=tmp_path,
          progress=False)
    ck = load_checkpoint(tmp_path / "stage1.pt")
    model = build_model(cfg, "I", seed=5)
    fresh = params_of(model)
    assert load_shared(model, ck, cfg) == ["detector", "fusion"]
    now = params_of(model)
    assert same(now, ck["model"], "edd.") and same(now, ck["model"], "unet.")
    assert same(now, fresh, "detector.") and same(now, fresh, "fusion.")     # the object branch keeps its init
    with pytest.raises(CheckpointError, match="do not fit the model of setting IV"):
        load_shared(build_model(cfg, "IV"), ck, cfg)
    c0, c1, c2 = cfg.unet.channels
    other = dataclasses.replace(cfg, unet=dataclasses.replace(cfg.unet, channels=(c0, c1 - 8, c2)))
    with pytest.raises(CheckpointError, match="another config"):
        load_shared(build_model(other, "I"), ck, other)
    # the detector's own fields do not matter for a checkpoint without a detector (stage 1 of III):
    # an arm with another head branches from the same stage 1 ...
    heights = override(cfg, "det.bev_pool", "heights")
    model = build_model(heights, "I", seed=5)
    assert load_shared(model, ck, heights) == ["detector", "fusion"]
    assert same(params_of(model), ck["model"], "edd.") and same(params_of(model), ck["model"], "unet.")
    # ... but they do for one with a detector, named in the error
    ck_i = {**ck, "model": build_model(cfg, "I", seed=5).state_dict(), "setting": "I"}
    with pytest.raises(CheckpointError, match="det.bev_pool"):
        load_into(build_model(heights, "I", seed=5), ck_i, heights)
    load_into(build_model(cfg, "I", seed=6), ck_i, cfg)


def test_configure_stage_flags():
    model = build_model(get_config("lite"), "I")
    configure_stage(model, 3)
    assert not any(p.requires_grad for p in model.detector.parameters())
    assert not model.detector.training
    assert all(p.requires_grad for p in model.unet.parameters())
    configure_stage(model, 2)
    assert all(p.requires_grad for p in model.detector.parameters()) and model.detector.training
    assert all(p.requires_grad for p in model.edd.parameters())
    configure_stage(model, 2, train_backbone=False)           # cfg.train.stage2_backbone = False
    assert not any(p.requires_grad for p in model.edd.parameters()) and not model.edd.training
    assert all(p.requires_grad for p in model.detector.parameters())


def test_settings_without_detection_skip_stages(tmp_path, ssc_train):
    res = train(lite((2, 5, 5)), setting="III", ssc_dataset=ssc_train, det_dataset=None, collate=collate,
                out_dir=tmp_path, progress=False)
    assert sorted(k for k in res if k != "model") == [1]
    assert not (tmp_path / "stage2.pt").exists()


def test_resume_reaches_the_uninterrupted_weights(tmp_path, ssc_train):
    torch.set_num_threads(1)
    cfg = lite((5, 0, 0))

    def run(out, stop_at=None, resume=False):
        torch.manual_seed(0)
        model = build_model(cfg, "III")

        def on_step(rec):
            if stop_at is not None and rec["step"] == stop_at:
                raise KeyboardInterrupt

        train_stage(model, ssc_train, collate, cfg, setting="III", stage=1, steps=5, out_dir=out,
                    device=torch.device("cpu"), resume=resume, ckpt_every=2, progress=False, on_step=on_step)
        return params_of(model)

    full = run(tmp_path / "a")
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "b", stop_at=3)                 # dies after step 3; last.pt holds step 2
    assert load_checkpoint(tmp_path / "b" / "last.pt")["step"] == 2
    resumed = run(tmp_path / "b", resume=True)
    assert full.keys() == resumed.keys()
    for k in full:
        assert torch.equal(full[k], resumed[k]), k
    hist = load_checkpoint(tmp_path / "b" / "stage1.pt")["history"]
    assert [h["step"] for h in hist] == [0, 1, 2, 3, 4]


def test_nan_loss_stops_with_the_step_and_keeps_the_last_good_checkpoint(tmp_path, ssc_train, monkeypatch):
    import ocsop_lite.training as tr

    real = tr.stage_loss
    calls = {"n": 0}

    def poisoned(*a, **k):
        terms = real(*a, **k)
        calls["n"] += 1
        if calls["n"] == 3:                            # step index 2
            terms["total"] = terms["total"] * float("nan")
        return terms

    monkeypatch.setattr(tr, "stage_loss", poisoned)
    cfg = lite((5, 0, 0))
    model = build_model(cfg, "III")
    with pytest.raises(TrainingError, match="non-finite loss at step 2"):
        train_stage(model, ssc_train, collate, cfg, setting="III", stage=1, steps=5, out_dir=tmp_path,
                    device=torch.device("cpu"), ckpt_every=1, progress=False)
    ck = load_checkpoint(tmp_path / "last.pt")
    assert ck["step"] == 2 and not ck["done"]
    assert all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point())


def test_bad_checkpoints_are_named(tmp_path, ssc_train):
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="broken.pt: not a readable checkpoint"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="missing.pt: checkpoint not found"):
        load_checkpoint(tmp_path / "missing.pt")
    cfg = lite((1, 0, 0))
    train(cfg, setting="III", ssc_dataset=ssc_train, det_dataset=None, collate=collate, out_dir=tmp_path / "r",
          progress=False)
    ck = load_checkpoint(tmp_path / "r" / "stage1.pt")
    c0, c1, c2 = cfg.unet.channels
    other = dataclasses.replace(cfg, unet=dataclasses.replace(cfg.unet, channels=(c0, c1 - 8, c2)))
    with pytest.raises(CheckpointError, match=rf"unet\.channels: checkpoint \({c0}, {c1}, {c2}\) vs model "
                                              rf"\({c0}, {c1 - 8}, {c2}\)"):
        load_into(build_model(other, "III"), ck, other, "stage1.pt")
    # a budget change is not structural: the weights load
    load_into(build_model(lite((9, 9, 9)), "III"), ck, lite((9, 9, 9)))
    # weights of another setting: named
    with pytest.raises(CheckpointError, match="setting I"):
        load_into(build_model(cfg, "I"), ck, cfg)
    model, cfg2, _ = model_from_checkpoint(tmp_path / "r" / "stage1.pt")
    assert cfg2 == cfg and not model.training


DDP_SCRIPT = r"""
import os, sys, torch, torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP
from ocsop_lite.config import get_config, override
from ocsop_lite.data.dataset import SemanticKITTIDataset, collate
from ocsop_lite.model.ocsop import build_model
from ocsop_lite.training import train_stage
torch.set_num_threads(1)
dist.init_process_group("gloo")
rank = dist.get_rank()
cfg = get_config("lite")
ds = SemanticKITTIDataset(sys.argv[1], cfg, split=["00", "08"], require_label=True, cache=True)
torch.manual_seed(0)
model = build_model(cfg, "III")
init = torch.cat([p.detach().flatten().clone() for p in model.parameters()])
train_stage(model, ds, collate, cfg, setting="III", stage=1, steps=1, out_dir=sys.argv[2], device=torch.device("cpu"),
            progress=False, rank=rank, world=2, wrap=lambda m: DDP(m, find_unused_parameters=True))
flat = torch.cat([p.detach().flatten() for p in model.parameters()])
gathered = [torch.zeros_like(flat) for _ in range(2)]
dist.all_gather(gathered, flat)
if rank == 0:
    print("IDENTICAL", bool(torch.equal(gathered[0], gathered[1])), "MOVED", bool(not torch.equal(init, flat)))
dist.destroy_process_group()
"""


def _killed_by_signal(r: subprocess.CompletedProcess) -> bool:
    """torch.distributed.run's report of a rank that died by a signal (negative exit code)."""
    return r.returncode != 0 and "ChildFailedError" in r.stderr and "exitcode  : -" in r.stderr


def test_ddp_two_processes_keep_identical_parameters(tmp_path):
    """Two gloo ranks, one DDP step: the parameters are equal on both ranks and have moved.

    Up to two retries, on another port, only when a rank died by a signal: in one CI run of 20
    or so, rank 1 aborted inside torch ("terminate called without an active exception",
    SIGABRT) after the step, which ten reruns here never repeated; in round 12 a CI run beside
    a training job (load above 2 on 2 cores) saw rank 0 abort the same way during its step and
    the test fail with the one retry it then allowed, while three direct runs of the same script
    beside the same job passed.  A killed run is no evidence either way; a wrong result
    or an error exit of a run no signal killed, or a third death, fails the test."""
    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT)
    env = dict(os.environ, OMP_NUM_THREADS="1", MASTER_ADDR="127.0.0.1")
    for attempt, port in enumerate(("29517", "29527", "29537")):
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
               "--master_port", port, str(script), str(SAMPLES / "semantic_kitti"), str(tmp_path / f"run{attempt}")]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
        if attempt < 2 and _killed_by_signal(r):
            continue
        break
    assert r.returncode == 0, r.stderr[-3000:]
    assert "IDENTICAL True MOVED True" in r.stdout, r.stdout + r.stderr[-2000:]


def cli(*args, cwd=REPO):
    return subprocess.run([sys.executable, "-m", "ocsop_lite", *args], capture_output=True, text=True, cwd=cwd,
                          env=dict(os.environ, OMP_NUM_THREADS="2"), timeout=600)


def test_train_predict_evaluate_cli(tmp_path):
    run = tmp_path / "run"
    r = cli("train", "--data", str(SAMPLES), "--out", str(run), "--setting", "I", "--steps", "1", "1", "1",
            "--no-progress", "--device", "cpu")
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)
    assert summary["setting"] == "I" and summary["stage3"]["steps"] == 1
    pred = tmp_path / "pred"
    r = cli("predict", "--checkpoint", str(run / "stage3.pt"), "--root", str(SAMPLES / "semantic_kitti"),
            "--out", str(pred), "--sequences", "08", "--no-progress", "--device", "cpu")
    assert r.returncode == 0, r.stderr[-3000:]
    files = sorted((pred / "sequences" / "08" / "predictions").glob("*.label"))
    assert files and all(f.stat().st_size == 256 * 256 * 32 * 2 for f in files)
    r = cli("evaluate", "--pred", str(pred), "--gt", str(SAMPLES / "semantic_kitti"), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout)
    assert {"iou", "precision", "recall", "miou", "miou_obj", "miou_bg", "per_class"} <= set(m)


def test_cli_errors_are_one_line(tmp_path):
    r = cli("train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and r.stderr.startswith("error: --data") and "Traceback" not in r.stderr
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"\x00" * 10)
    r = cli("predict", "--checkpoint", str(bad), "--root", str(SAMPLES / "semantic_kitti"), "--out", str(tmp_path / "p"))
    assert r.returncode == 2 and "x.pt: not a readable checkpoint" in r.stderr and "Traceback" not in r.stderr


def test_a_later_stage_starts_from_the_earlier_checkpoint(tmp_path, ssc_train):
    from ocsop_lite.errors import UserError

    cfg = lite((2, 2, 2))
    with pytest.raises(UserError, match=r"stage1\.pt does not exist"):
        train(cfg, setting="I", ssc_dataset=ssc_train, det_dataset=ssc_train, collate=collate, out_dir=tmp_path,
              stages=(2,), progress=False)
    train(cfg, setting="I", ssc_dataset=ssc_train, det_dataset=ssc_train, collate=collate, out_dir=tmp_path,
          stages=(1,), progress=False)
    train(cfg, setting="I", ssc_dataset=ssc_train, det_dataset=ssc_train, collate=collate, out_dir=tmp_path,
          stages=(2,), progress=False)
    s1 = load_checkpoint(tmp_path / "stage1.pt")["model"]
    s2 = load_checkpoint(tmp_path / "stage2.pt")["model"]
    assert same(s1, s2, "unet.")            # the U-Net came from stage 1, untouched by stage 2


def test_lr_schedule_warms_up_and_decays():
    from ocsop_lite.training import lr_at

    cfg = lite((100, 0, 0))
    rates = [lr_at(i, 100, cfg) for i in range(100)]
    assert rates[0] == pytest.approx(cfg.train.lr / 5)          # 5 warm-up steps
    assert rates[4] == pytest.approx(cfg.train.lr)
    assert all(a >= b for a, b in zip(rates[4:], rates[5:]))    # then non-increasing
    assert rates[-1] < 0.01 * cfg.train.lr
    const = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, schedule="constant"))
    assert {lr_at(i, 100, const) for i in range(100)} == {cfg.train.lr}


def test_optimiser_equals_the_per_parameter_adamw_bit_for_bit():
    """training.optimiser runs AdamW over lists of tensors (foreach); the weights after steps
    with changing learning rates, gradients of every scale and some parameters without a
    gradient equal those of PyTorch's per-parameter loop (foreach=False) bit for bit."""
    from ocsop_lite.training import lr_at, optimiser

    cfg = lite((12, 0, 0))
    torch.manual_seed(3)
    a = build_model(cfg, "I")
    b = build_model(cfg, "I")
    b.load_state_dict(a.state_dict())
    pa, pb = list(a.parameters()), list(b.parameters())
    oa = optimiser(cfg, pa)
    ob = torch.optim.AdamW(pb, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay, foreach=False)
    assert oa.param_groups[0]["foreach"] is True
    g = torch.Generator().manual_seed(5)
    for step in range(12):
        for i, (x, y) in enumerate(zip(pa, pb)):
            if (i + step) % 7 == 0:                                   # no gradient this step
                x.grad = y.grad = None
                continue
            grad = torch.randn(x.shape, generator=g) * 10.0 ** float(torch.randint(-6, 3, (1,), generator=g))
            x.grad, y.grad = grad.clone(), grad.clone()
        for o in (oa, ob):
            for group in o.param_groups:
                group["lr"] = lr_at(step, 12, cfg)
        oa.step()
        ob.step()
    assert all(torch.equal(x, y) for x, y in zip(pa, pb))
    assert not all(torch.equal(x, y) for x, y in zip(pa, build_model(cfg, "I").parameters()))
