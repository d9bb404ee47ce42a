"""Smoke test of ``python -m ocsop_lite bench`` (issue 8): the command runs and writes the
documented JSON keys. It asserts nothing about time. The helpers the figures rest on
(candidate set, byte counter, peak-memory probe, Python-loop NMS, the shapely reference,
the workload built by ``build_model`` and its probe) are checked on cases whose answer is
known."""
from __future__ import annotations

import contextlib
import json
import math
import sys

import pytest
import torch

from ocsop_lite import bench
from ocsop_lite.bench.references import shapely_iou
from ocsop_lite.bench.workload import Workload
from ocsop_lite.cli import main
from ocsop_lite.config import SETTINGS, get_config
from ocsop_lite.model.nms import box_iou_bev, nms_rotated
from ocsop_lite.model.ocsop import build_model


@pytest.fixture(scope="module")
def quick_json(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("bench") / "tmp.json"
    assert main(["bench", "--quick", "--skip-full", "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_json_has_the_documented_keys(quick_json):
    r = quick_json
    for key in ("preset", "device", "forward_ms", "train_step_ms", "peak_mem_mb", "gflops", "machine", "ratios",
                "targets", "scaling", "load_before", "load_after", "notes", "synthetic_frame_ms",
                "synthetic_frame_lite_ms"):
        assert key in r, key
    assert r["preset"] == "lite" and r["device"] == "cpu"
    for key in ("forward_ms", "train_step_ms"):
        assert set(r[key]) == {"total", *bench.STAGES}, key
        assert all(isinstance(v, float) and v > 0 for v in r[key].values()), r[key]
    for key in ("matmul_gflops", "conv3d_gflops", "copy_gbs"):
        assert r["machine"][key] > 0
    assert set(r["ratios"]["to_floor"]) == {"total", *bench.STAGES}
    for key in ("lifting_vs_scatter_reference", "deformable_attention_vs_loop_reference", "nms_vs_python_loop"):
        assert r["ratios"]["speedup"][key] > 0
    assert [row["scale"] for row in r["scaling"]["grid"]] == [4]
    assert {t["name"] for t in r["targets"]} and all("met" in t for t in r["targets"])
    # the FLOP count of the U-Net is a property of the architecture, not of the machine
    assert r["gflops"]["count"]["unet"] > 0 and r["gflops"]["count"]["nms"] == 0
    # the sections folded in from the former benchmarks/ scripts
    assert set(r["parameters_m"]) == set(SETTINGS) and all(v > 0 for v in r["parameters_m"].values())
    assert r["main_branch"]["forward_stage1_ms"] > 0
    assert r["main_branch"]["forward_stage1_gflop"] == pytest.approx(
        r["gflops"]["count"]["edd"] + r["gflops"]["count"]["unet"], rel=1e-6)   # stage 1 = EDD, lifting, U-Net
    assert r["object_branch"]["fusion_concat_ms"] > 0 and set(r["object_branch"]["head_nms_fusion_ms"]) == {"I", "II"}
    assert set(r["forward_total_breakdown_ms"]) == set(bench.STAGES)
    assert r["model_forward_ms"] > 0
    # the compute floor is the counted FLOPs over this run's conv3d ceiling
    cf, ceil = r["compute_floor"], r["machine"]["conv3d_gflops"]
    assert cf["forward_gflop"] == pytest.approx(r["gflops"]["count"]["total"], rel=1e-9)
    assert cf["stage3_step_gflop"] > 2 * cf["forward_gflop"]                 # the backward costs about two forwards
    assert cf["forward_ms"] == pytest.approx(cf["forward_gflop"] / ceil * 1e3, rel=1e-9)
    assert cf["stage3_step_ms"] == pytest.approx(cf["stage3_step_gflop"] / ceil * 1e3, rel=1e-9)
    assert cf["ceiling_share_needed"]["issue13_train_step"] == pytest.approx(cf["stage3_step_ms"] / 125, rel=1e-9)


def test_checks_inside_the_run_agree(quick_json):
    c = quick_json["checks"]
    assert c["lifting_nearest_vs_scatter_max_abs"] < 1e-9          # float64, exact equality by construction
    assert c["deformable_attention_max_abs"] < 1e-4
    assert c["nms_python_loop_same_keep"] and c["nms_kept"] == 20
    assert quick_json["kept_boxes"] == 20
    assert c["iou_vs_shapely_max_abs"] < 1e-6                      # shapely is a test dependency


def test_street_candidates_give_exactly_the_cars():
    boxes, scores, cars = bench.street_candidates(20, 50, seed=0)
    assert boxes.shape == (50, 7) and scores.shape == (50,) and cars.shape == (20, 7)
    iou = box_iou_bev(cars.double(), cars.double())
    assert torch.allclose(iou, torch.eye(20, dtype=torch.float64))  # the cars do not overlap
    keep = nms_rotated(boxes.double(), scores.double(), 0.7)
    kept = boxes[keep].double()
    # every car survives exactly once, every duplicate is suppressed
    match = box_iou_bev(kept, cars.double()) > 0.99
    assert len(keep) == 20 and match.sum(0).eq(1).all()


def test_python_loop_nms_matches_the_package():
    boxes = bench.random_boxes(40, spread=12.0, seed=1).double()
    scores = torch.rand(40, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    assert torch.equal(bench.nms_python_loop(boxes, scores, 0.3), nms_rotated(boxes, scores, 0.3))
    # and with an IoU the package does not compute (shapely polygons), so the loop is independent
    assert torch.equal(bench.nms_python_loop(boxes, scores, 0.3, iou_fn=shapely_iou), nms_rotated(boxes, scores, 0.3))


def test_byte_and_flop_counters_on_known_ops():
    a, b = torch.randn(100, 200), torch.randn(200, 50)
    flops, nbytes = bench.count_work(lambda: a @ b)
    assert flops == 2 * 100 * 200 * 50
    assert nbytes == 4 * (100 * 200 + 200 * 50 + 100 * 50)
    x = torch.randn(1000)
    assert bench.count_work(lambda: x.view(10, 100))[1] == 0         # views move no bytes


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc probe")
def test_peak_memory_sees_a_64_mb_tensor():
    r = bench.peak_mem(lambda: torch.ones(16 * 2 ** 20).sum(), torch.device("cpu"))
    assert r["delta_mb"] >= 0.9 * 64, r
    assert math.isfinite(r["peak_mb"]) and r["peak_mb"] >= r["delta_mb"]


def test_shapely_reference_on_hand_cases():
    pytest.importorskip("shapely")
    a = torch.tensor([[0.0, 0, 0, 2, 2, 2, 0]], dtype=torch.float64)
    b = torch.tensor([[1.0, 0, 0, 2, 2, 2, 0], [0.0, 0, 0, 2, 2, 2, math.pi / 4], [9.0, 0, 0, 2, 2, 2, 0],
                      [0.0, 0, 0.5, 2, 2, 1, 0]], dtype=torch.float64)
    octagon = 4 * (math.sqrt(2) - 1) * 2                      # square vs the same square turned 45 degrees
    bev, iou3 = shapely_iou(a, b), shapely_iou(a, b, mode="3d")
    assert bev.shape == (1, 4) and bev.dtype == torch.float64
    assert bev[0].tolist() == pytest.approx([1 / 3, octagon / (8 - octagon), 0.0, 1.0])
    assert iou3[0].tolist() == pytest.approx([1 / 3, octagon * 2 / (16 - octagon * 2), 0.0, 4 / 8])
    with pytest.raises(ValueError, match="mode"):
        shapely_iou(a, b, mode="2d")


@pytest.fixture(scope="module")
def workload():
    torch.manual_seed(0)
    return Workload(get_config("lite"), torch.device("cpu"))


def test_the_workload_is_the_model_that_trains(workload):
    cfg = workload.cfg
    ref = build_model(cfg, "I")
    got = {k: tuple(v.shape) for k, v in workload.model.state_dict().items()}
    assert got == {k: tuple(v.shape) for k, v in ref.state_dict().items()}       # same modules, same widths
    assert type(workload.model.fusion) is type(ref.fusion)
    assert workload.model.fusion.voxel_size == pytest.approx(cfg.grid.level_voxel_size(cfg.fusion.level))


def test_fixed_candidates_reach_the_fusion(workload):
    w = workload
    with torch.no_grad():
        det = w.model.detector(torch.randn(1, w.cfg.edd.feat_channels, *w.cfg.grid.lift_dims))
        dec = w.model.detector.decode(det)
        K = dec["boxes"].shape[1]
        assert torch.allclose(dec["boxes"][0], w.cand_boxes[:K], atol=1e-5)      # decoded = the street set
        assert torch.allclose(dec["scores"][0], w.cand_scores[:K], atol=1e-6)
        out = w.forward(3)
        assert len(out["boxes"][0]) == w.cfg.det.max_boxes == 20
        with w.candidates(False):                                              # the detector's own peaks
            own = w.model.detector(torch.zeros(1, w.cfg.edd.feat_channels, *w.cfg.grid.lift_dims))
        assert not torch.allclose(own["peak_xy"][0], w.cand_boxes[:K, :2])


def test_probe_records_every_part_and_leaves_nothing_behind(workload):
    w = workload
    inputs = w.stage_inputs()
    for name in bench.STAGES:
        assert name in inputs, name
    f3d = inputs["unet"][0][0]
    assert f3d.shape == (1, w.cfg.unet.channels[0], *w.cfg.grid.lift_dims)
    assert inputs["latent"].shape == (1, w.cfg.unet.channels[-1], *w.cfg.grid.latent_dims)
    with torch.no_grad():                                     # a part called alone gives what it gave inside
        assert torch.equal(w.model.soft_lift(*inputs["lifting"][0]), f3d)
    bd = w.breakdown(3)
    assert set(bd) == set(bench.STAGES) and all(v > 0 for v in bd.values())
    for obj, attr in (p for parts in w.parts().values() for p in parts):
        assert attr not in vars(obj), attr                     # the wrappers are gone


def test_pipeline_benchmark_times_real_training_steps():
    """bench.pipeline's child trains through training.train_stage (loading and augmentation in
    the step); its figures are gaps between steps. Nothing about their size is asserted."""
    from ocsop_lite.bench import pipeline

    r = pipeline._child("disk", 6)
    assert r["mode"] == "disk" and r["steps"] == 6 and r["threads"] >= 1
    assert 0 < r["median_ms"] <= r["max_ms"] and r["mean_ms"] > 0
    assert pipeline.main(["--steps", "3"]) == 2                               # too few steps to drop the warm-up
    assert pipeline.main(["--modes", "disk", "tape"]) == 2                    # no such mode
    assert pipeline.main(["--modes", "stream1r2", "--prefetch", "2", "0"]) == 2   # a depth must be >= 1


def test_frame_step_pairs_time_a_step_then_a_frame(workload):
    """Issue 12's paired ratio: one (stage-3 step, lite frame) pair a frame, frame / step each,
    the median of them; the model is left as training_section leaves it (eval, all trainable)."""
    from ocsop_lite.bench.run import frame_step_pairs

    m = workload.model
    before = {k: v.clone() for k, v in m.state_dict().items()}
    try:
        r = frame_step_pairs(workload, contextlib.nullcontext(), frames=range(1, 3))
    finally:
        m.load_state_dict(before)                       # the module's other tests keep their weights
    assert r["frames"] == [1, 2] and len(r["pairs_ms"]) == 2
    assert all(st > 0 and f > 0 for st, f in r["pairs_ms"])
    assert r["ratios"] == [f / st for st, f in r["pairs_ms"]]
    assert r["median_ratio"] == (r["ratios"][0] + r["ratios"][1]) / 2
    assert not m.training and all(p.requires_grad for p in m.parameters())
