"""How much of this CPU's conv3d ceiling a 3D convolution reaches, by width, at the lite grids.

Issue 13 asks the lite 3D U-Net for at least 50 % of the conv3d ceiling (`bench`'s
Conv3d(128, 128, 3) on (32, 32, 8)). The lite U-Net runs its convolutions 16-96 channels wide on
the lifting grid (64 x 64 x 8), the half grid (32 x 32 x 4) and the latent (16 x 16 x 2). This
script times one Conv3d(c, c, k) at each of those grids for c from 8 to 128, forward (no grad)
and forward + backward (input and weight gradients), on one thread as the lite preset trains,
and divides its GFLOP/s by the ceiling measured in the same process. It answers: at which widths
does oneDNN reach half the ceiling here, and what does a wider convolution cost in time?

Then it records every convolution of one lite stage-3 forward of setting I (`bench`'s workload,
eval, through a dispatch mode that sees each ``aten.convolution``; the U-Net's factorised
1x1x3 convolutions run as 2D convolutions over reshaped tensors, so they show as 2D) and times
each alone the same way: where the model's convolution time goes and how much of the ceiling each
reaches.

Last, it times the U-Net stage itself (``model.unet.encode`` + ``decode`` on that forward's F3D,
eval, as `bench`'s "unet" stage) and profiles it by op, so that the time outside convolutions
shows beside the convolutions' own.

    python docs/conv_widths.py docs/conv_widths_r19_amd_1.json

Times are warm medians (`ocsop_lite.bench.measure.time_ms`); run it on a quiet machine.
"""
from __future__ import annotations

import json
import math
import sys
import time

import torch
import torch.nn.functional as F
from torch.profiler import profile
from torch.utils._python_dispatch import TorchDispatchMode

from ocsop_lite.bench.measure import cpu_name, machine_ceilings, time_ms
from ocsop_lite.bench.workload import Workload
from ocsop_lite.config import get_config
from ocsop_lite.io_utils import atomic_write_text

WIDTHS = (8, 16, 24, 32, 48, 64, 96, 128)
GRIDS = {"lifting 64x64x8": (64, 64, 8), "half 32x32x4": (32, 32, 4), "latent 16x16x2": (16, 16, 2)}
KERNELS = {"3x3x3": (3, 3, 3), "1x1x3": (1, 1, 3)}
LITE_WIDTH = {"lifting 64x64x8": 16, "half 32x32x4": 32, "latent 16x16x2": 96}   # unet.channels of the lite preset


def time_conv(conv, x: torch.Tensor, w: torch.Tensor, flops: float, ceiling: float, reps: int) -> dict:
    """``conv(x, w)`` timed forward (no grad) and forward + backward (input and weight gradients);
    GFLOP/s and shares of ``ceiling`` (forward + backward counts 3x the forward's ``flops``)."""
    dev = torch.device("cpu")
    with torch.no_grad():
        fwd = time_ms(lambda: conv(x, w), device=dev, reps=reps, warmup=3)["median"]
        g = torch.randn(conv(x, w).shape)                          # the output's gradient
    xg, wg = x.clone().requires_grad_(True), w.clone().requires_grad_(True)

    def step():
        xg.grad = wg.grad = None
        conv(xg, wg).backward(g)

    both = time_ms(step, device=dev, reps=reps, warmup=3)["median"]
    return {"fwd_ms": fwd, "fwd_bwd_ms": both, "gflop_fwd": flops / 1e9,
            "fwd_gflops": flops / fwd / 1e6, "fwd_bwd_gflops": 3 * flops / both / 1e6,
            "fwd_share": flops / fwd / 1e6 / ceiling, "fwd_bwd_share": 3 * flops / both / 1e6 / ceiling}


def one(c: int, grid: tuple[int, int, int], k: tuple[int, int, int], ceiling: float, reps: int) -> dict:
    """One Conv3d(c, c, k) (no bias, 'same' padding) on a (1, c, *grid) input."""
    pad = tuple(s // 2 for s in k)
    x, w = torch.randn(1, c, *grid), torch.randn(c, c, *k) * 0.1   # (1, C, X, Y, Z), (C, C, kx, ky, kz)
    flops = 2 * c * c * math.prod(k) * math.prod(grid)
    return {"width": c, **time_conv(lambda xx, ww: F.conv3d(xx, ww, padding=pad), x, w, flops, ceiling, reps)}


class _Convs(TorchDispatchMode):
    """Records the arguments of every aten.convolution call."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        if func is torch.ops.aten.convolution.default:
            x, wt, b, stride, pad, dil, transposed, opad, groups = args
            self.calls.append(dict(inp=list(x.shape), weight=list(wt.shape), bias=b is not None, stride=list(stride),
                                   pad=list(pad), dil=list(dil), transposed=bool(transposed), opad=list(opad),
                                   groups=groups, out=list(out.shape)))
        return out


def lite_model_convs(w, ceiling: float, reps: int) -> list[dict]:
    """Every convolution of one lite stage-3 forward of ``w`` (bench's Workload, setting I), timed alone."""
    rec = _Convs()
    with torch.no_grad(), rec:
        w.model(w.batch, stage=3)
    rows = []
    for c in rec.calls:
        k = c["weight"]
        x, wt = torch.randn(c["inp"]), torch.randn(k) * 0.1
        b = torch.randn(k[1] * c["groups"] if c["transposed"] else k[0]) if c["bias"] else None
        # FLOPs: 2 per multiply-add; a transposed conv's are counted over its input, a conv's over its output
        flops = 2 * math.prod(c["inp"] if c["transposed"] else c["out"]) * math.prod(k[1:])

        def conv(xx, ww, c=c, b=b):
            return torch.ops.aten.convolution(xx, ww, b, c["stride"], c["pad"], c["dil"], c["transposed"],
                                              c["opad"], c["groups"])

        rows.append({**c, "dims": len(k) - 2, **time_conv(conv, x, wt, flops, ceiling, reps)})
    return rows


def unet_stage(w, reps: int) -> dict:
    """The U-Net stage's forward of ``w`` (median ms) and its profile: self ms of each op (and input shapes)."""
    dev = torch.device("cpu")
    x = w.stage_inputs()["unet"][0][0]                              # F3D (1, 16, 64, 64, 8)
    u = w.model.unet

    def fwd():
        latent, skips = u.encode(x)
        return u.decode(latent, skips)                              # (1, 20, 128, 128, 16)

    with torch.no_grad():
        ms = time_ms(fwd, device=dev, reps=reps, warmup=3)["median"]
        with profile(record_shapes=True) as prof:
            for _ in range(reps):
                fwd()
    by_op: dict = {}
    for e in prof.key_averages():
        by_op[e.key] = by_op.get(e.key, 0.0) + e.self_cpu_time_total / 1e3 / reps
    shaped = sorted(prof.key_averages(group_by_input_shape=True), key=lambda e: -e.self_cpu_time_total)[:15]
    conv_ops = ("aten::mkldnn_convolution", "aten::_convolution", "aten::convolution", "aten::_slow_conv2d_forward",
                "aten::slow_conv3d_forward", "aten::slow_conv_dilated3d")
    total = sum(by_op.values())
    return {"forward_ms": ms, "profiled_self_ms": total,
            "convolution_self_ms": sum(v for k, v in by_op.items() if k in conv_ops),
            "by_op_ms": dict(sorted(by_op.items(), key=lambda kv: -kv[1])[:15]),
            "top_shaped": [{"op": e.key, "self_ms": e.self_cpu_time_total / 1e3 / reps, "calls": e.count // reps,
                            "input_shapes": str(e.input_shapes)[:200]} for e in shaped]}


def main(out: str, reps: int = 9) -> None:
    torch.set_num_threads(1)
    t0 = time.time()
    ceil = machine_ceilings(torch.device("cpu"), quick=False, reps=reps)
    rows = []
    for gname, grid in GRIDS.items():
        for kname, k in KERNELS.items():
            for c in WIDTHS:
                r = {**one(c, grid, k, ceil["conv3d_gflops"], reps), "grid": gname, "kernel": kname}
                rows.append(r)
                print(f"{gname:16s} {kname} c={c:3d}  fwd {r['fwd_ms']:8.2f} ms {r['fwd_share']:6.1%}"
                      f"   fwd+bwd {r['fwd_bwd_ms']:8.2f} ms {r['fwd_bwd_share']:6.1%}", flush=True)
    w = Workload(get_config("lite"), torch.device("cpu"))          # the model both parts below read
    model_rows = lite_model_convs(w, ceil["conv3d_gflops"], reps)
    summary = {}
    for dims in (2, 3):
        rr = [r for r in model_rows if r["dims"] == dims]
        gf = sum(r["gflop_fwd"] for r in rr)
        tf, tb = sum(r["fwd_ms"] for r in rr), sum(r["fwd_bwd_ms"] for r in rr)
        summary[f"{dims}d"] = {"convs": len(rr), "gflop_fwd": gf, "fwd_ms": tf, "fwd_bwd_ms": tb,
                               "fwd_share": gf / tf * 1e3 / ceil["conv3d_gflops"],
                               "fwd_bwd_share": 3 * gf / tb * 1e3 / ceil["conv3d_gflops"]}
        print(f"lite model, {dims}D convolutions: {len(rr)}, {gf:.3f} GFLOP, forward {tf:.1f} ms "
              f"({summary[f'{dims}d']['fwd_share']:.0%}), forward + backward {tb:.1f} ms "
              f"({summary[f'{dims}d']['fwd_bwd_share']:.0%})", flush=True)
    unet = unet_stage(w, reps)
    print(f"U-Net stage forward {unet['forward_ms']:.1f} ms; profiled {unet['profiled_self_ms']:.1f} ms, of which "
          f"convolution ops {unet['convolution_self_ms']:.1f} ms; largest: "
          + ", ".join(f"{r['op']} {r['self_ms']:.1f}" for r in unet["top_shaped"][:4]), flush=True)
    ceil_after = machine_ceilings(torch.device("cpu"), quick=False, reps=reps)
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    doc = {"command": "python docs/conv_widths.py " + out, "cpu": cpu_name(), "torch": torch.__version__,
           "threads": torch.get_num_threads(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
           "ceilings_before": ceil, "ceilings_after": ceil_after, "load_after": load,
           "lite_widths": LITE_WIDTH, "wall_s": round(time.time() - t0, 1),
           "share": "GFLOP/s over ceilings_before.conv3d_gflops (forward + backward counts 3x the forward's FLOPs)",
           "rows": rows, "lite_model_convs": model_rows, "lite_model_summary": summary,
           "unet_stage": unet}
    atomic_write_text(out, json.dumps(doc, indent=1) + "\n")
    print(f"conv3d ceiling {ceil['conv3d_gflops']:.1f} -> {ceil_after['conv3d_gflops']:.1f} GFLOP/s; wrote {out}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python docs/conv_widths.py OUT.json")
    main(sys.argv[1])
