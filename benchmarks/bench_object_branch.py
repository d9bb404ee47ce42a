"""Timings of the object branch at the lite preset (CPU), as quoted in docs/object_branch.md.

    python benchmarks/bench_object_branch.py [--threads 2]

1. detection head + decode + NMS + fusion (settings I and II), batch 1, 20 boxes, inference;
2. rotated BEV IoU of 1000 x 1000 boxes: street-like spread (typical) and all overlapping
   (worst case);
3. vectorised deformable attention vs its loop reference (Q = 20 queries, lite sizes).
Medians over repeated runs; the machine's other load shows up in the numbers.
"""
from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from ocsop_lite.config import get_config
from ocsop_lite.model.detector import BEVDetector
from ocsop_lite.model.fusion import BoxFusion, ConcatBoxFusion, deformable_attention_core, deformable_attention_reference
from ocsop_lite.model.nms import batched_select, box_iou_bev


def timeit(fn, repeat=20, warmup=3):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1000 * statistics.median(ts)


def street_boxes(n, gen):
    b = torch.zeros(n, 7)
    b[:, 0] = torch.rand(n, generator=gen) * 51.2
    b[:, 1] = torch.rand(n, generator=gen) * 51.2 - 25.6
    b[:, 2] = -1.0
    b[:, 3] = 3.5 + 1.5 * torch.rand(n, generator=gen)
    b[:, 4] = 1.5 + 0.5 * torch.rand(n, generator=gen)
    b[:, 5] = 1.5
    b[:, 6] = (torch.rand(n, generator=gen) * 2 - 1) * math.pi
    return b


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    cfg = get_config("lite")
    print(f"threads={torch.get_num_threads()} preset=lite torch={torch.__version__}")

    # 1. head + NMS + fusion
    d, f = cfg.det, cfg.fusion
    C_lat = cfg.unet.channels[-1]
    det = BEVDetector(in_channels=cfg.edd.feat_channels, num_classes=len(d.classes), bev_channels=d.bev_channels,
                      bev_layers=d.bev_layers, mlp_hidden=d.mlp_hidden, top_k=d.top_k, grid_origin=cfg.grid.origin,
                      cell_size=cfg.grid.lift_voxel_size).eval()
    box_dim = 8 + len(d.classes) + 1
    common = dict(latent_channels=C_lat, box_dim=box_dim, dim=f.dim, grid_origin=cfg.grid.origin,
                  latent_voxel_size=cfg.grid.lift_voxel_size * 4, footprint_margin=f.footprint_margin)
    fus1 = BoxFusion(heads=f.heads, points=f.points, offset_scale=f.offset_scale, **common).eval()
    fus2 = ConcatBoxFusion(**common).eval()
    f3d = torch.randn(1, cfg.edd.feat_channels, *cfg.grid.lift_dims)
    latent = torch.randn(1, C_lat, *cfg.grid.latent_dims)
    boxes20 = street_boxes(20, gen)
    vec20 = torch.rand(20, box_dim, generator=gen)
    vec20[:, :6] = boxes20[:, :6]

    def head_nms():
        out = det(f3d)
        dec = det.decode(out)
        return batched_select(list(dec["boxes"]), list(dec["scores"]), d.obj_threshold, d.nms_iou, d.max_boxes)

    with torch.no_grad():
        t_head = timeit(lambda: det(f3d))
        t_head_nms = timeit(head_nms)
        t_f1 = timeit(lambda: fus1(latent, [boxes20], [vec20]))
        t_f2 = timeit(lambda: fus2(latent, [boxes20], [vec20]))
    print(f"head {t_head:.1f} ms | head+decode+NMS (top-{d.top_k}) {t_head_nms:.1f} ms | "
          f"fusion I (20 boxes) {t_f1:.1f} ms | fusion II {t_f2:.1f} ms | "
          f"total I {t_head_nms + t_f1:.1f} ms, II {t_head_nms + t_f2:.1f} ms")

    # 2. rotated IoU 1000 x 1000
    a, b = street_boxes(1000, gen), street_boxes(1000, gen)
    t_iou = timeit(lambda: box_iou_bev(a, b), repeat=10)
    dense_a, dense_b = a.clone(), b.clone()
    dense_a[:, :2] = torch.rand(1000, 2, generator=gen) * 1.0        # every pair overlaps
    dense_b[:, :2] = torch.rand(1000, 2, generator=gen) * 1.0
    t_dense = timeit(lambda: box_iou_bev(dense_a, dense_b), repeat=3, warmup=1)
    print(f"rotated BEV IoU 1000x1000: street-like {t_iou:.1f} ms | all pairs overlapping {t_dense:.0f} ms")

    # 3. deformable attention, vectorised vs loop
    M, K, Dh = f.heads, f.points, f.dim // f.heads
    v = torch.randn(1, M, Dh, *cfg.grid.latent_dims)
    loc = torch.rand(1, 20, M, K, 3) * 2 - 1
    w = torch.softmax(torch.randn(1, 20, M, K), -1)
    t_vec = timeit(lambda: deformable_attention_core(v, loc, w), repeat=50)
    t_ref = timeit(lambda: deformable_attention_reference(v, loc, w), repeat=3, warmup=1)
    print(f"deformable attention Q=20 M={M} K={K}: vectorised {t_vec:.3f} ms | loop reference {t_ref:.0f} ms | "
          f"speed-up {t_ref / t_vec:.0f}x")


if __name__ == "__main__":
    main()
