"""BEV detector: peaks, target assignment (1 m / 2 m), heatmap targets vs a loop, box
encoding round trip, loss behaviour, bad input, and a tiny over-fit that must find its boxes."""
import math
import time

import pytest
import torch

from ocsop_lite.config import get_config
from ocsop_lite.detection_eval import DetectionEvaluator
from ocsop_lite.model.detector import (BEVDetector, assign_targets, bev_input, cell_centres, decode, decode_boxes,
                                       detection_loss, encode_boxes, extract_peaks, gaussian_radius,
                                       heatmap_targets)
from ocsop_lite.model.nms import batched_select

ORIGIN = (0.0, -25.6, -2.0)


def _lite_detector(**kw):
    cfg = get_config("lite")
    d = cfg.det
    args = dict(in_channels=cfg.edd.feat_channels, num_classes=len(d.classes), bev_channels=d.bev_channels,
                bev_layers=d.bev_layers, mlp_hidden=d.mlp_hidden, top_k=d.top_k, grid_origin=cfg.grid.origin,
                cell_size=cfg.grid.lift_voxel_size, z_range=(cfg.grid.origin[2], cfg.grid.origin[2] + 6.4))
    args.update(kw)
    return cfg, BEVDetector(**args)


def test_peaks_on_synthetic_heatmap():
    heat = torch.full((2, 1, 16, 12), -8.0)
    spots = [(3, 4, 5.0), (10, 2, 3.0), (12, 11, 4.0)]
    for ix, iy, v in spots:
        heat[0, 0, ix, iy] = v
        heat[0, 0, ix + 1 if ix + 1 < 16 else ix - 1, iy] = v - 1.0   # a neighbour: not a local max
    heat[1, 0, 0, 0] = 2.0
    scores, peaks = extract_peaks(heat, 3)
    assert peaks[0].tolist() == [[3, 4], [12, 11], [10, 2]]           # by descending score
    assert torch.allclose(scores[0], torch.sigmoid(torch.tensor([5.0, 4.0, 3.0])))
    assert peaks[1, 0].tolist() == [0, 0] and scores[1, 1:].max() < 1e-3
    xy = cell_centres(peaks, ORIGIN, 0.8)
    assert torch.allclose(xy[0, 0], torch.tensor([3.5 * 0.8, -25.6 + 4.5 * 0.8]))
    with pytest.raises(ValueError, match="top_k"):
        extract_peaks(heat, 16 * 12 + 1)


def test_assign_targets_boundaries():
    gt = torch.tensor([[0.0, 0.0], [10.0, 0.0]])
    peaks = torch.tensor([[1.0, 0.0],      # exactly 1 m: positive
                          [0.0, 1.0001],   # just beyond 1 m: ignored
                          [2.0, 0.0],      # exactly 2 m: ignored
                          [0.0, -2.0001],  # beyond 2 m: negative
                          [9.5, 0.2],      # near the second GT
                          [5.0, 0.0]])     # 5 m from both: negative
    label, matched = assign_targets(peaks, gt, 1.0, 2.0)
    assert label.tolist() == [1, -1, -1, 0, 1, 0]
    assert matched.tolist()[0] == 0 and matched.tolist()[4] == 1
    label, matched = assign_targets(peaks, gt[:0])
    assert label.tolist() == [0] * 6 and matched.tolist() == [-1] * 6


def test_encode_decode_round_trip():
    gen = torch.Generator().manual_seed(0)
    boxes = torch.rand(20, 7, generator=gen) * torch.tensor([50, 50, 3, 4, 2, 2, 6]) + torch.tensor([0, -25, -2, 0.3, 0.3, 0.3, -3])
    peak = boxes[:, :2] + torch.randn(20, 2, generator=gen) * 0.4
    back = decode_boxes(encode_boxes(boxes, peak, 0.8, -1.0), peak, 0.8, -1.0)
    assert torch.allclose(back[:, :6], boxes[:, :6], atol=1e-4)
    assert torch.allclose(torch.remainder(back[:, 6] - boxes[:, 6] + math.pi, 2 * math.pi) - math.pi,
                          torch.zeros(20), atol=1e-4)


def _centernet_radius(h: float, w: float, min_overlap: float = 0.1) -> float:
    """CenterNet's gaussian_radius written out in plain floats: the smallest of its three cases
    (each the larger root of its quadratic, halved as CenterNet's code does), in cells."""
    o = min_overlap
    r1 = ((h + w) + math.sqrt((h + w) ** 2 - 4 * w * h * (1 - o) / (1 + o))) / 2
    r2 = (2 * (h + w) + math.sqrt((2 * (h + w)) ** 2 - 16 * (1 - o) * w * h)) / 2
    a3, b3, c3 = 4 * o, -2 * o * (h + w), (o - 1) * w * h
    r3 = (b3 + math.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def test_gaussian_radius_hand_computed():
    # car 4.5 x 1.8 m at 0.8 m cells = 5.625 x 2.25 cells: case 3, b = -0.2 * 7.875 = -1.575,
    # c = -0.9 * 12.656 = -11.391, (b + sqrt(b^2 - 1.6 c)) / 2 = (-1.575 + 4.550) / 2 = 1.4877
    assert float(gaussian_radius(torch.tensor([5.625]), torch.tensor([2.25]))) == pytest.approx(1.48767, abs=1e-4)
    gen = torch.Generator().manual_seed(3)
    lw = torch.rand(200, 2, generator=gen) * 20 + 0.2
    got = gaussian_radius(lw[:, 0], lw[:, 1])
    ref = torch.tensor([_centernet_radius(float(a), float(b)) for a, b in lw])
    assert torch.allclose(got, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("min_sigma", [0.1, 0.8])
def test_heatmap_targets_against_loop(min_sigma):
    boxes = torch.tensor([[10.0, 0.0, -1, 4.5, 1.8, 1.5, 0.2], [11.5, 1.0, -1, 0.7, 0.6, 1.7, 0],
                          [30.0, -8.0, -1, 9.0, 2.6, 3.2, 0.0],          # truck: radius 2.46 cells
                          [80.0, 0.0, -1, 4.0, 2.0, 1.5, 0.0]])          # last: outside the grid
    hm = heatmap_targets([boxes, boxes[:0]], 64, 64, ORIGIN, 0.8, min_sigma=min_sigma)
    assert hm.shape == (2, 1, 64, 64) and hm[1].max() == 0
    ref = torch.zeros(64, 64)
    sigmas = []
    for b in boxes[:3]:
        cx, cy = math.floor(b[0] / 0.8), math.floor((b[1] + 25.6) / 0.8)
        r = _centernet_radius(float(b[3]) / 0.8, float(b[4]) / 0.8)
        sigma = max(min_sigma, (2 * math.floor(r) + 1) / 6)          # CenterPoint's rule
        sigmas.append(sigma)
        for i in range(64):
            for j in range(64):
                ref[i, j] = max(ref[i, j], math.exp(-((i - cx) ** 2 + (j - cy) ** 2) / (2 * sigma ** 2)))
    if min_sigma < 0.5:                      # the radius decides every sigma: 3/6, 1/6, 5/6
        assert sigmas == pytest.approx([0.5, 1 / 6, 5 / 6])
    assert torch.allclose(hm[0, 0], ref, atol=1e-6)
    assert hm[0, 0, 12, 32] == 1.0 and (hm == 1.0).sum() == 3


def test_forward_shapes_and_gt_insertion():
    torch.manual_seed(0)
    cfg, det = _lite_detector()
    f3d = torch.randn(2, cfg.edd.feat_channels, *cfg.grid.lift_dims)
    out = det(f3d)
    K, C = cfg.det.top_k, len(cfg.det.classes)
    assert out["heatmap"].shape == (2, 1, 64, 64) and out["peaks"].shape == (2, K, 2)
    assert out["peaks"].dtype == torch.long and out["peak_xy"].shape == (2, K, 2)
    assert out["box_reg"].shape == (2, K, 8) and out["cls_logits"].shape == (2, K, C)
    assert out["obj_logits"].shape == (2, K)
    assert det.heatmap_head[-1].bias.item() == pytest.approx(-2.19)              # CenterNet prior 0.1
    assert 0.03 < torch.sigmoid(out["heatmap"]).mean() < 0.3
    gt = torch.tensor([[10.1, 0.3, -1, 4, 1.8, 1.5, 0], [20.0, 5.0, -1, 4, 1.8, 1.5, 0]])
    out = det(f3d, gt_boxes=[gt, gt[:0]])
    cells = torch.floor((gt[:, :2] - torch.tensor([0.0, -25.6])) / 0.8).long()
    for c in cells:
        assert (out["peaks"][0] == c).all(-1).any()
    assert torch.equal(out["peaks"][0, :K - 2], det(f3d)["peaks"][0, :K - 2])
    assert torch.equal(out["peaks"][1], det(f3d)["peaks"][1])
    many = torch.cat([gt] * 40)
    many[:, 0] = torch.linspace(1, 50, 80)                    # more GT boxes than K: clipped to K
    assert det(f3d, gt_boxes=[many, gt])["peaks"].shape == (2, K, 2)
    dec = det.decode(out)
    assert dec["boxes"].shape == (2, K, 7) and dec["vectors"].shape == (2, K, 8 + C + 1)
    assert (dec["boxes"][..., 3:6] > 0).all()


def test_loss_terms_and_bad_input():
    torch.manual_seed(0)
    cfg, det = _lite_detector()
    f3d = torch.randn(1, cfg.edd.feat_channels, *cfg.grid.lift_dims)
    gt = torch.tensor([[10.1, 0.3, -1, 4, 1.8, 1.5, 0.5]])
    out = det(f3d, gt_boxes=[gt])
    losses = detection_loss(out, [gt], [torch.tensor([0])], cell_size=0.8)
    assert set(losses) == {"det_obj", "det_reg", "det_cls", "det_heatmap"}
    assert all(torch.isfinite(v) and v > 0 for v in losses.values())
    sum(losses.values()).backward()
    assert det.mlp_reg[0].weight.grad.abs().sum() > 0
    # the regression loss is exactly the weighted Smooth L1 of the one positive
    pos = (torch.cdist(out["peak_xy"][0], gt[:, :2]) <= 1.0)[:, 0]
    t = encode_boxes(gt.expand(int(pos.sum()), 7), out["peak_xy"][0][pos], 0.8, -1.0)
    w = torch.tensor([2.0, 2, 1, 1, 1, 1, 0.5, 0.5])
    l2 = detection_loss(out, [gt], [torch.tensor([0])], cell_size=0.8, reg_weights=tuple(w.tolist()))
    sl1 = torch.nn.functional.smooth_l1_loss(out["box_reg"][0][pos], t, reduction="none", beta=1 / 9)
    assert torch.allclose(l2["det_reg"], (sl1 * w).sum() / pos.sum())
    # no GT: reg/cls are zero but differentiable
    l0 = detection_loss(det(f3d), [gt[:0]], [torch.zeros(0, dtype=torch.long)], cell_size=0.8)
    assert l0["det_reg"] == 0 and l0["det_cls"] == 0 and l0["det_obj"] > 0
    sum(l0.values()).backward()
    bad = gt.clone()
    bad[0, 6] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        detection_loss(out, [bad], [torch.tensor([0])])
    bad = gt.clone()
    bad[0, 4] = -1.0
    with pytest.raises(ValueError, match="non-positive"):
        detection_loss(out, [bad], [torch.tensor([0])])
    with pytest.raises(ValueError, match="labels must be"):
        detection_loss(out, [gt], [torch.tensor([5])])
    with pytest.raises(ValueError, match="f3d"):
        det(torch.zeros(1, 16, 64, 64))


# --------------------------------------------------------------------------- tiny over-fit
GT_BOXES = torch.tensor([
    [12.0, -6.0, -1.0, 4.2, 1.8, 1.5, 0.1],
    [18.5, 5.5, -0.9, 4.6, 1.9, 1.6, -1.2],
    [30.0, -12.0, -1.0, 3.9, 1.7, 1.5, 2.5],
    [9.0, 7.0, -0.9, 0.7, 0.6, 1.75, 0.0],
    [25.0, 14.0, -0.9, 0.8, 0.6, 1.70, 1.0],
    [38.0, 3.0, -0.9, 1.8, 0.6, 1.7, -0.5],
])
GT_LABELS = torch.tensor([0, 0, 0, 1, 1, 2])


def _synthetic_f3d(cfg, gen):
    """Noise plus, on every lifting voxel inside a GT box footprint (BEV), a class pattern."""
    C, (X, Y, Z) = cfg.edd.feat_channels, cfg.grid.lift_dims
    f3d = 0.3 * torch.randn(1, C, X, Y, Z, generator=gen)
    patterns = torch.randn(len(cfg.det.classes), C, generator=gen)
    xy = cell_centres(torch.stack(torch.meshgrid(torch.arange(X), torch.arange(Y), indexing="ij"), -1),
                      cfg.grid.origin, cfg.grid.lift_voxel_size)                                    # (X, Y, 2)
    for b, l in zip(GT_BOXES, GT_LABELS):
        d = xy - b[:2]
        c, s = math.cos(b[6]), math.sin(b[6])
        inside = ((c * d[..., 0] + s * d[..., 1]).abs() <= b[3] / 2 + 0.4) & ((-s * d[..., 0] + c * d[..., 1]).abs() <= b[4] / 2 + 0.4)
        f3d[0, :, inside] += patterns[l][:, None, None]          # (C, n_inside, Z) += (C, 1, 1)
    return f3d


def test_tiny_overfit_finds_its_boxes():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    cfg, det = _lite_detector(top_k=32)
    f3d = _synthetic_f3d(cfg, gen)
    opt = torch.optim.Adam(det.parameters(), lr=3e-3)
    t0 = time.perf_counter()
    for step in range(200):
        out = det(f3d, gt_boxes=[GT_BOXES])
        losses = detection_loss(out, [GT_BOXES], [GT_LABELS], cell_size=cfg.grid.lift_voxel_size)
        opt.zero_grad()
        sum(losses.values()).backward()
        opt.step()
    elapsed = time.perf_counter() - t0
    det.eval()
    with torch.no_grad():
        out = det(f3d)
        dec = det.decode(out)
    boxes, scores, keep = batched_select(list(dec["boxes"]), list(dec["scores"]), cfg.det.obj_threshold,
                                         cfg.det.nms_iou, cfg.det.max_boxes)
    ev = DetectionEvaluator(classes=cfg.det.classes)
    ev.add(boxes[0], scores[0], dec["labels"][0][keep[0]], GT_BOXES, GT_LABELS, peak_xy=out["peak_xy"][0])
    res = ev.compute()
    print({k: round(float(v.detach()), 4) for k, v in losses.items()}, res["map"], res["candidate_recall"], f"{elapsed:.1f}s")
    assert res["candidate_recall"] == 1.0
    assert res["map"]["bev@loose"] > 50.0
    assert res["map"]["3d@loose"] > 30.0


def test_bev_input_against_loops():
    """bev_pool "mean" is the mean over Z' (the paper); "heights" puts layer z of channel c in
    BEV channel c * Z' + z, checked element by element against a loop."""
    g = torch.Generator().manual_seed(3)
    f3d = torch.randn(2, 3, 5, 4, 6, generator=g, dtype=torch.float64)          # (B, C, X', Y', Z')
    B, C, X, Y, Z = f3d.shape
    mean = torch.zeros(B, C, X, Y, dtype=torch.float64)
    stack = torch.zeros(B, C * Z, X, Y, dtype=torch.float64)
    for b in range(B):
        for c in range(C):
            for x in range(X):
                for y in range(Y):
                    mean[b, c, x, y] = sum(f3d[b, c, x, y, z] for z in range(Z)) / Z
                    for z in range(Z):
                        stack[b, c * Z + z, x, y] = f3d[b, c, x, y, z]
    assert torch.allclose(bev_input(f3d, "mean"), mean, rtol=0, atol=1e-12)
    assert torch.equal(bev_input(f3d, "heights"), stack)
    with pytest.raises(ValueError, match="bev_pool"):
        bev_input(f3d, "max")


def test_heights_detector_reads_each_layer():
    """With bev_pool="heights" the head's first convolution has C * Z' inputs and tells the
    layers apart: moving the content of one layer to another changes the heatmap, which the
    mean over Z' cannot see. A wrong Z' and an unknown pool are refused by name."""
    cfg, det = _lite_detector(bev_pool="heights", heights=8)
    _, mean_det = _lite_detector()
    C = cfg.edd.feat_channels
    assert det.bev_cnn[0].weight.shape[1] == C * 8 and mean_det.bev_cnn[0].weight.shape[1] == C
    det.eval(), mean_det.eval()
    f = torch.zeros(1, C, 64, 64, 8)
    f[:, :, 30:34, 30:34, 1] = 1.0                                   # something in layer 1 ...
    g = torch.zeros_like(f)
    g[:, :, 30:34, 30:34, 6] = 1.0                                   # ... the same in layer 6
    with torch.no_grad():
        assert torch.equal(mean_det(f)["heatmap"], mean_det(g)["heatmap"])
        assert not torch.allclose(det(f)["heatmap"], det(g)["heatmap"])
    with pytest.raises(ValueError, match="8 Z' layers"):
        det(torch.zeros(1, C, 64, 64, 4))
    with pytest.raises(ValueError, match="bev_pool"):
        _lite_detector(bev_pool="max")
