"""The controlled ablation (issue 11): the branch-from-stage-1 protocol on tiny budgets (the
arms start from byte-identical stage-1 weights; detection is reported from the state it
describes), the official-grid scores against a hand scoring, the depth AbsRel against a
hand loop, the order verdict against hand cases, the ablation's JSON and table, the demo."""
from __future__ import annotations

import math

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ocsop_lite import experiments as ex
from ocsop_lite.config import get_config
from ocsop_lite.data.dataset import collate

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "data_samples"


def lite(steps=(2, 2, 2)):
    cfg = get_config("lite")
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=steps))


@pytest.fixture(scope="module")
def data():
    torch.set_num_threads(1)
    ssc, det, val = ex.datasets(lite(), SAMPLES)
    return ex.Data(ssc, det, val, collate)


ORDERS: list = []          # (phase name, stage whose data order ``training.batches`` drew) of the protocol run


@pytest.fixture(scope="module")
def protocol(tmp_path_factory, data):
    """Every arm of one seed, steps (2, 2, 2), on the sample frames (~30 s on one core)."""
    import ocsop_lite.training as tr

    out = tmp_path_factory.mktemp("protocol")
    real_batches, real_train_stage = tr.batches, tr.train_stage
    current = {}

    def train_stage(*a, **k):
        current["name"] = f"{k.get('setting')}/{k.get('name')}"
        return real_train_stage(*a, **k)

    def batches(dataset, batch_size, seed, stage, *a, **k):
        ORDERS.append((current["name"], stage))
        return real_batches(dataset, batch_size, seed, stage, *a, **k)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tr, "batches", batches)
        mp.setattr(tr, "train_stage", train_stage)
        recs = ex.run_seed(lite(), 0, data, out, arms=ex.ARMS, progress=False)
    return recs, out


def test_continuations_draw_stage_3s_data_order(protocol):
    """III's continuations see the frames of I's stage 3 in the same order (same seed, same stage)."""
    orders = dict(ORDERS)
    assert orders["III/stage1"] == 1 and orders["I/stage2"] == orders["II/stage2"] == 2
    assert orders["III/continue"] == orders["I/stage3"] == orders["II/stage3"] == 3
    assert orders["IV/stage1"] == 1


def test_arms_start_from_byte_identical_stage1_weights(protocol):
    from ocsop_lite.checkpoint import load_checkpoint
    from ocsop_lite.model.ocsop import build_model
    from ocsop_lite.training import load_shared

    recs, out = protocol
    cfg = lite()
    # the stage-1 checkpoint's EDD + U-Net, hashed independently of the run
    ck = load_checkpoint(out / "stage1" / "stage1.pt")
    ref = build_model(cfg, "III", seed=0)
    load_shared(ref, ck, cfg)
    stage1 = ex.weights_sha256(ref)
    assert recs["stage1"]["sha256"] == stage1 != recs["stage1"]["init_sha256"]       # stage 1 trained
    edd_arms = [a for a in ex.ARMS if a != "IV"]
    assert {recs[a]["start_sha256"] for a in edd_arms} == {stage1}
    # I and II keep their seeded object branch; IV's U-Net starts where stage 1's did
    for arm in ("I", "II"):
        fresh = build_model(cfg, arm, seed=0)
        assert recs[arm]["object_branch_start_sha256"] == ex.weights_sha256(fresh, ("detector.", "fusion."))
    assert recs["IV"]["unet_init_sha256"] == recs["stage1"]["unet_init_sha256"]
    # budgets: III (=SSC) = s3, III (=total) = s2 + s3, IV = s1 + s2 + s3
    steps = {a: {k: v["steps"] for k, v in recs[a]["phases"].items()} for a in recs}
    assert steps["stage1"] == {"stage1": 2} and steps["III (=SSC)"] == {"continue": 2}
    assert steps["III (=total)"] == {"continue": 4} and steps["IV"] == {"stage1": 6}
    assert steps["I"] == steps["II"] == {"stage2": 2, "stage3": 2}
    assert (out / "III_SSC" / "continue.pt").exists() and (out / "I" / "stage3.pt").exists()
    # the arms did train away from the common start
    from ocsop_lite.checkpoint import model_from_checkpoint

    finals = {ex.weights_sha256(model_from_checkpoint(recs[a]["checkpoint"])[0])
              for a in ("I", "II", "III (=SSC)", "III (=total)")}
    assert len(finals) == 4 and stage1 not in finals


def test_detection_is_reported_from_the_state_it_describes(protocol, data):
    from ocsop_lite.checkpoint import model_from_checkpoint
    from ocsop_lite.inference import evaluate_detection

    recs, out = protocol
    for stage in (2, 3):
        model, cfg, _ = model_from_checkpoint(out / "I" / f"stage{stage}.pt")
        again = evaluate_detection(model, data.ssc_val, collate, cfg)
        got = recs["I"]["detection"][f"after_stage{stage}"]
        assert got["candidate_recall"] == again["candidate_recall"]
        same = lambda a, b: (a == b) or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))
        flat = lambda d, p="": ([x for k, v in sorted(d.items()) for x in flat(v, f"{p}{k}.")] if isinstance(d, dict)
                                else [(p, d)])
        ga, aa = flat(got["ap"]), flat(again["ap"])
        assert [k for k, _ in ga] == [k for k, _ in aa] and all(same(a, b) for (_, a), (_, b) in zip(ga, aa)), (ga, aa)
    # the stage-3 record is the final model's: the lite-grid evaluation of I agrees on the peaks
    assert recs["I"]["metrics"]["detection"]["candidate_recall"] == recs["I"]["detection"]["after_stage3"][
        "candidate_recall"]


def test_every_arm_has_both_grids_and_the_diagnostics_differ_only_in_the_fusion(protocol):
    recs, _ = protocol
    for arm in ex.ARMS:
        r = recs[arm]
        assert r["official"]["n_frames"] == 1 and "256x256x32" in r["official"]["grid"]
        assert r["metrics"]["n_frames"] == 1
        # scored on 256 x 256 x 32 voxels, not on the preset's downsampled labels
        f = get_config("lite").grid.scale ** 3
        assert f > 1 and 0.5 * f < r["official"]["all"]["n_voxels"] / r["metrics"]["all"]["n_voxels"] < 1.5 * f
    assert recs["I (no fusion)"]["fusion_mode"] == "off" and recs["I (GT boxes)"]["fusion_mode"] == "gt"
    assert recs["I (no fusion)"]["checkpoint"] == recs["I"]["checkpoint"]
    assert recs["IV"]["depth"]["source"].startswith("noisy_depth")
    assert recs["I"]["depth"]["source"] == "EDD expected depth"


def test_official_scores_equal_a_hand_scoring(tmp_path, data):
    """official_scores (predict tree -> evaluate_tree) = upsampled predictions scored by hand
    against the full-resolution label file with .invalid masked."""
    from ocsop_lite import classes
    from ocsop_lite.data import semantic_kitti as sk
    from ocsop_lite.evaluation import SSCMetrics, upsample_labels
    from ocsop_lite.inference import official_scores, predict_batch
    from ocsop_lite.model.ocsop import build_model

    cfg = lite()
    model = build_model(cfg, "III", seed=3).eval()
    res = official_scores(model, data.ssc_val, collate, cfg, tmp_path)
    assert not (tmp_path / "pred").exists()                                  # the 4 MiB tree is removed
    hand = SSCMetrics()
    for i, (seq, frame) in enumerate(data.ssc_val.frames):
        pred = predict_batch(model, collate([data.ssc_val[i]]))["pred"][0].numpy()    # the preset's output grid
        p = sk.frame_paths(data.ssc_val.root, seq, frame)
        target = classes.to_learning(sk.read_label(p["label"]))                     # (256, 256, 32)
        target[sk.read_bits(p["invalid"])] = classes.IGNORE
        hand.add(upsample_labels(pred, 256 // pred.shape[0]), target)
    assert res["all"]["confusion"] == hand.compute()["all"]["confusion"]
    assert res["fov"] is not None                                            # calib.txt is in the tree


def test_evaluate_both_equals_the_two_passes(tmp_path, data):
    """evaluate_both (one forward a frame, the tree written as it goes) gives exactly
    evaluate_model's and official_scores' results, detection included, and removes its tree."""
    import json

    from ocsop_lite.evaluation import to_jsonable
    from ocsop_lite.inference import evaluate_both, evaluate_model, official_scores
    from ocsop_lite.model.ocsop import build_model

    cfg = lite()
    model = build_model(cfg, "I", seed=2).eval()
    lite_a, off_a = evaluate_both(model, data.ssc_val, collate, cfg, tmp_path / "both")
    assert not (tmp_path / "both" / "pred").exists()
    lite_b = evaluate_model(model, data.ssc_val, collate, cfg)
    off_b = official_scores(model, data.ssc_val, collate, cfg, tmp_path / "two")
    assert lite_a["detection"] is not None
    assert json.dumps(to_jsonable(lite_a), sort_keys=True) == json.dumps(to_jsonable(lite_b), sort_keys=True)
    assert json.dumps(to_jsonable(off_a), sort_keys=True) == json.dumps(to_jsonable(off_b), sort_keys=True)


def test_depth_absrel_matches_a_hand_loop(data):
    from ocsop_lite.inference import depth_absrel
    from ocsop_lite.model.lifting import depth_bin_centres
    from ocsop_lite.model.ocsop import build_model

    cfg = lite()
    model = build_model(cfg, "III", seed=1).eval()
    got = depth_absrel(model, data.ssc_val, collate, cfg)
    item = data.ssc_val[0]
    with torch.no_grad():
        logits = model.edd(item["img"][None])[0][0][0].double()            # (D, h, w)
    D, h, w = logits.shape
    e = cfg.edd
    centres = depth_bin_centres(d_min=e.depth_min, d_max=e.depth_max, num_bins=D, spacing=e.depth_spacing).numpy()
    prob = torch.softmax(logits, 0).numpy()
    depth = item["depth"].numpy()
    H, W = depth.shape
    num, n = 0.0, 0
    for i in range(h):
        for j in range(w):
            # adaptive pooling's block of output pixel (i, j), min over the pixels with a depth
            blk = depth[(i * H) // h: -(-(i + 1) * H // h), (j * W) // w: -(-(j + 1) * W // w)]
            blk = blk[blk > 0]
            if blk.size == 0:
                continue
            d = float(blk.min())
            if not (e.depth_min <= d < e.depth_max):
                continue
            est = sum(prob[k, i, j] * centres[k] for k in range(D))
            num += abs(est - d) / d
            n += 1
    assert got["n_pixels"] == n and got["size"] == (h, w)
    assert got["absrel"] == pytest.approx(num / n, rel=1e-5)
    # setting IV with a user's depth map: AbsRel of that map
    iv = build_model(cfg, "IV", seed=1).eval()
    ds = [dict(data.ssc_val[0])]
    ds[0]["ext_depth"] = ds[0]["depth"] * 1.1
    r = depth_absrel(iv, ds, collate, cfg)
    assert r["source"] == "ext_depth" and r["absrel"] == pytest.approx(0.1, abs=1e-5)


def test_order_verdict_against_hand_cases():
    from ocsop_lite.report_tables import order_verdict

    text, res = order_verdict({"I": [8.0, 8.2, 7.8], "II": [6.0, 6.3, 5.7], "III": [3.4, 3.5, 3.3],
                               "IV": [2.0, 2.2, 1.8]})
    assert res["holds"] and "**holds**" in text
    assert [s["status"] for s in res["steps"]] == ["holds"] * 3
    assert res["steps"][0]["difference"] == pytest.approx(2.0) and res["steps"][0]["spread"] == pytest.approx(0.3)
    _, res = order_verdict({"I": [3.0, 4.0, 5.0], "II": [3.5, 3.5, 3.6], "III": [4.0, 3.0, 3.0], "IV": [0, 0, 0.1]})
    assert [s["status"] for s in res["steps"]] == ["smaller than the spread: not a result",
                                                    "smaller than the spread: not a result", "holds"]
    assert not res["holds"]
    _, res = order_verdict({"I": [1.0, 1.1], "II": [3.0, 3.1], "III": [0.0, 0.1], "IV": [0.0, 0.0]})
    assert res["steps"][0]["status"] == "reversed"
    text, res = order_verdict({"I": [5.0], "II": [4.0], "III": [3.0], "IV": [2.0]})
    assert not res["holds"] and all(s["status"] == "one seed: no spread, not a result" for s in res["steps"])
    _, res = order_verdict({"I": [5.0, 5.0], "III": [1.0, 1.0]}, ("I", "II", "III"))
    assert res["steps"][0]["status"] == "not measured"


def test_ablation_writes_json_and_table_with_two_seeds(tmp_path):
    cfg = lite((1, 1, 1))
    res = ex.ablation(cfg, SAMPLES, tmp_path, arms=("III (=SSC)",), seeds=(0, 1), progress=False,
                      command="python -m ocsop_lite ablation --test")
    doc = json.loads((tmp_path / "ablation.json").read_text())
    assert doc["command"] == "python -m ocsop_lite ablation --test" and doc["wall_seconds"] > 0 and doc["complete"]
    assert doc["seeds"] == [0, 1] and doc["lr_rule"] == ex.LR_RULE
    runs = doc["records"]["III (=SSC)"]
    assert len(runs) == 2 and runs[0]["start_sha256"] != runs[1]["start_sha256"]       # seeds differ
    assert runs[0]["start_sha256"] == res[0]["stage1"]["sha256"]
    assert {"lite", "official", "depth", "phases"} <= set(runs[0])
    assert runs[0]["official"]["grid"].startswith("256x256x32")
    table = (tmp_path / "table2.md").read_text()
    assert "Command: `python -m ocsop_lite ablation --test`" in table
    assert "## Table II, official grid 256x256x32" in table and "I (paper)" in table
    dims = "x".join(map(str, cfg.grid.dims))
    assert f"## Table II, lite grid {dims}" in table and " ± " in table
    assert "## The chain, link by link" in table
    lite_part = table.split("## Table II, lite grid")[1].split("##")[0]
    assert "(paper)" not in lite_part                      # the paper's numbers stand beside the official ones only
    # the table is a function of the JSON alone
    from ocsop_lite.report import ablation_markdown

    assert ablation_markdown(doc) == table


def test_stream_hook(monkeypatch, data):
    from ocsop_lite.errors import UserError

    cfg = lite()
    assert ex.training_sets(cfg, 0, data.ssc_train, data.det_train) == (data.ssc_train, data.det_train)
    if ex.stream_available():                                  # the synthetic world's stream, one per seed
        from ocsop_lite.data.synthetic.stream import SyntheticStream

        s, d = ex.training_sets(cfg, 0, None, None, stream=True)
        assert isinstance(s, SyntheticStream) and isinstance(d, SyntheticStream) and s.seed == 0
    monkeypatch.setattr(ex, "stream_available", lambda: False)
    with pytest.raises(UserError, match="--stream needs ocsop_lite.data.synthetic.stream.streaming_datasets"):
        ex.training_sets(cfg, 0, data.ssc_train, data.det_train, stream=True)
    with pytest.raises(UserError, match="unknown arm 'V'"):
        ex.expand_arms(["V"])
    assert ex.expand_arms(["I (no fusion)"]) == ("I", "I (no fusion)")


def test_demo_runs_the_protocol_and_reports_both_grids(tmp_path):
    res = ex.demo(tmp_path / "demo", cfg=lite((1, 1, 1)), data_dir=SAMPLES, progress=False, stream=False)
    m = res["metrics"]
    assert {"stage1", *ex.DEMO_ARMS} <= set(m) and "III (=total)" not in m      # III (=total): the ablation's
    assert len({m[a]["start_sha256"] for a in ("I", "III (=SSC)", "I (no fusion)")}) == 1
    report = (tmp_path / "demo" / "report.md").read_text()
    assert "official grid 256x256x32" in report and f"lite grid {'x'.join(map(str, get_config('lite').grid.dims))}" in report
    assert "after stage 2" in report and "after stage 3" in report
    for f in ("model_I.pt", "model_III_SSC.pt", "per_class_iou.png", "bev_val.png", "metrics.json"):
        assert (tmp_path / "demo" / f).exists(), f


def test_report_arm_table_counts_stage_1s_own_seconds():
    from ocsop_lite.report import arm_time_rows

    records = {"stage1": {"phases": {"stage1": {"steps": 200, "seconds": 93.9}}},
               "I": {"phases": {"stage2": {"steps": 500, "seconds": 84.0}, "stage3": {"steps": 200, "seconds": 111.0}},
                     "train_seconds": 195.0},
               "I (no fusion)": {"phases": {}, "train_seconds": 0.0}}
    assert arm_time_rows(records)[2:] == ["| stage1 | stage1 200 | 94 |", "| I | stage2 500, stage3 200 | 195 |",
                                          "| I (no fusion) | evaluation only | 0 |"]


def test_ablation_cli_records_the_command(tmp_path):
    out = tmp_path / "abl"
    r = subprocess.run([sys.executable, "-m", "ocsop_lite", "ablation", "--data", str(SAMPLES), "--out", str(out),
                        "--arms", "III (=SSC)", "--set", "train.steps=1,1,1", "--no-official", "--no-progress",
                        "--device", "cpu"], capture_output=True, text=True, cwd=REPO, timeout=600,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads((out / "ablation.json").read_text())
    assert doc["command"].startswith("python -m ocsop_lite ablation --data ")
    assert doc["command"].split("--data ")[1].split()[0] == "data_samples"   # absolute paths written relative
    assert "official" not in doc["records"]["III (=SSC)"][0]
    assert "## Table II, lite grid" in r.stdout
    assert np.isfinite(doc["wall_seconds"])


def test_paired_difference_against_hand_cases():
    from ocsop_lite.report_tables import paired_difference, table_paired

    r = paired_difference([1.0, 2.0, 3.0], [0.8, 1.9, 2.7])          # differences 0.2, 0.1, 0.3
    assert r["per_seed"] == pytest.approx([0.2, 0.1, 0.3])
    assert r["mean"] == pytest.approx(0.2) and r["std"] == pytest.approx(0.1)
    assert r["status"] == "a result (positive)"
    # a large mean with one seed of the other sign is not a result; nor a mean within its std
    assert paired_difference([1.0, 1.0, 1.0], [0.0, 0.0, 1.1])["status"].startswith("smaller")
    assert paired_difference([1.0, 2.0], [1.1, 1.0])["status"].startswith("smaller")   # 0.45 ± 0.78
    assert paired_difference([1.0], [0.0])["status"].startswith("one seed")
    assert paired_difference([float("nan")], [1.0])["status"] == "not measured"
    # the paired test sees what the arms' own spreads hide: b = a - 0.1 on every seed
    a = [5.0, 7.0, 9.0]
    assert paired_difference(a, [x - 0.1 for x in a])["status"] == "a result (positive)"
    text = table_paired({"I": {"miou_obj": a, "miou_bg": a, "miou": a, "car": a},
                         "III (=SSC)": {"miou_obj": [4.9, 6.9, 8.9], "miou_bg": a, "miou": a, "car": a}})
    row = next(l for l in text.splitlines() if l.startswith("| I - III (=SSC)"))
    assert "**+0.10 ± 0.00**" in row and "+0.00 ± 0.00" in row
