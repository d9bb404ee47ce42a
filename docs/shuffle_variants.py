"""The lite head's pixel shuffle timed alone, against a plain copy and one exact variant.

`unet3d.pixel_shuffle_3d` turns the (1, 160, 64, 64, 8) classifier output into the
(1, 20, 128, 128, 16) logits. A profile of the U-Net stage (docs/conv_widths.py) shows it as 160
block copies. This script times, one thread, warm medians:
  * the shipped blocked copy (``pixel_shuffle_3d``) and its definition (``_shuffle_by_permute``);
  * a variant of ours for r = 2: the two z-planes of each block packed as one complex64
    (real = plane 0, imag = plane 1), so that each 16-float output run along z is contiguous;
  * the gradient's inverse permutation, shipped and packed the same way;
  * a plain copy of the same 21 MB (the floor of any permutation).
Every variant is checked equal to the definition bit for bit (the float32 bits as int32).

    python docs/shuffle_variants.py docs/shuffle_variants_r19_amd_1.json
"""
from __future__ import annotations

import json
import sys

import torch

from ocsop_lite.bench.measure import cpu_name, time_ms
from ocsop_lite.io_utils import atomic_write_text
from ocsop_lite.model.unet3d import _shuffle_by_permute, _unshuffle_by_permute, pixel_shuffle_3d


def shuffle_packed(x: torch.Tensor) -> torch.Tensor:
    """pixel_shuffle_3d(x, 2) through complex64 pairs: (B, 8K, X, Y, Z) -> (B, K, 2X, 2Y, 2Z)."""
    B, C, X, Y, Z = x.shape
    K = C // 8
    src = x.reshape(B, K, 2, 2, 2, X, Y, Z)                                  # (B, K, i, j, l, X, Y, Z)
    c = torch.complex(src[:, :, :, :, 0], src[:, :, :, :, 1])                # (B, K, i, j, X, Y, Z) complex64
    f = torch.view_as_real(c).reshape(B, K, 2, 2, X, Y, 2 * Z)               # (B, K, i, j, X, Y, (Z, l))
    return f.permute(0, 1, 4, 2, 5, 3, 6).reshape(B, K, 2 * X, 2 * Y, 2 * Z)  # (B, K, X, i, Y, j, (Z, l))


def unshuffle_packed(g: torch.Tensor) -> torch.Tensor:
    """The inverse: (B, K, 2X, 2Y, 2Z) -> (B, 8K, X, Y, Z)."""
    B, K, Xr, Yr, Zr = g.shape
    X, Y, Z = Xr // 2, Yr // 2, Zr // 2
    t = g.reshape(B, K, X, 2, Y, 2, Zr).permute(0, 1, 3, 5, 2, 4, 6).contiguous()   # (B, K, i, j, X, Y, (Z, l))
    c = torch.view_as_complex(t.reshape(B, K, 2, 2, X, Y, Z, 2))                    # (B, K, i, j, X, Y, Z)
    return torch.stack((c.real, c.imag), dim=4).reshape(B, K * 8, X, Y, Z)          # (B, K, i, j, l, X, Y, Z)


def main(out: str, reps: int = 15) -> None:
    torch.set_num_threads(1)
    dev = torch.device("cpu")
    x = torch.randn(1, 160, 64, 64, 8)                       # the lite head's classifier output
    ref = _shuffle_by_permute(x, 2)
    g = torch.randn_like(ref)
    gref = _unshuffle_by_permute(g, 2)
    cases = {"shuffle, shipped (blocked copy)": (lambda: pixel_shuffle_3d(x, 2), ref),
             "shuffle, definition (one permuted copy)": (lambda: _shuffle_by_permute(x, 2), ref),
             "shuffle, complex64 pairs (ours, not shipped)": (lambda: shuffle_packed(x), ref),
             "gradient, shipped (inverse permutation)": (lambda: _unshuffle_by_permute(g, 2), gref),
             "gradient, complex64 pairs (ours, not shipped)": (lambda: unshuffle_packed(g), gref)}
    rows = {}
    for name, (fn, want) in cases.items():
        same = torch.equal(fn().view(torch.int32), want.view(torch.int32))
        rows[name] = {"ms": time_ms(fn, device=dev, reps=reps, warmup=3)["median"], "bit_equal": same}
        print(f"{name:48s} {rows[name]['ms']:7.2f} ms   bit-equal {same}", flush=True)
    rows["plain copy of the same 21 MB"] = {"ms": time_ms(lambda: x.clone(), device=dev, reps=reps, warmup=3)["median"]}
    print(f"{'plain copy of the same 21 MB':48s} {rows['plain copy of the same 21 MB']['ms']:7.2f} ms")
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    doc = {"command": "python docs/shuffle_variants.py " + out, "cpu": cpu_name(), "torch": torch.__version__,
           "threads": torch.get_num_threads(), "input": list(x.shape), "reps": reps, "load_after": load, "rows": rows}
    atomic_write_text(out, json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python docs/shuffle_variants.py OUT.json")
    main(sys.argv[1])
