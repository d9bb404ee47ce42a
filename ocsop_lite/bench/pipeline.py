"""Training-step time with and without the data pipeline: lite stage 1 (setting III) through
``training.train_stage``, so loading, the flip augmentation and on-the-fly scene generation are
all in the step, as in a real run.

    python -m ocsop_lite.bench.pipeline [--steps 48] [--rounds 2] [--json OUT]
    python -m ocsop_lite.bench.pipeline --modes stream1r2 --prefetch 2 16    # A/B of the worker's depth

Modes, each run in a fresh process (the lite thread rule of ``ocsop_lite.threads``: 1 intra-op
thread), in turn, ``--rounds`` times:

* ``disk``: the shipped frames of data_samples, read in the training process (the cheapest
  pipeline: a small PNG and a label file a step);
* ``stream0``: a new synthetic scene every step, made in the training process;
* ``stream1``: a new scene every step, made in one DataLoader worker beside the step (the
  lite preset's SSC stream since round 15: ``train.stream_reuse`` = 1);
* ``stream1r2``: one worker, each scene used twice (``train.stream_reuse`` = 2, the lite
  preset's rule before round 15, with which docs/ablation/xeon_before_round15 was trained).

Per-step time: the median of the gaps between consecutive steps after the first three (the
worker's start and the warm-up), in ms, and the mean, which is what sets a run's wall time: a
pipeline that falls behind shows as waits on some steps only (with reuse 2 the stream needs a
new scene at almost every step at the start of its 32-step blocks and almost none at their
end, so the default of 48 steps spans a block and a half).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

MODES = ("disk", "stream0", "stream1", "stream1r2")


def _child(mode: str, steps: int, prefetch: int | None = None) -> dict:
    """Runs in the measured process. ``prefetch``: the stream worker's depth
    (``training.STREAM_PREFETCH``) for this process; None keeps the package's."""
    from .. import threads as T

    chosen = T.configure(None, T.LITE_THREADS)
    T.tune_allocator()
    import dataclasses

    import torch

    from ..config import get_config
    from ..data.dataset import collate
    from ..data.samples import find_samples
    from ..experiments import datasets
    from ..model.ocsop import build_model
    from .. import training

    if prefetch is not None:
        training.STREAM_PREFETCH = prefetch

    cfg = get_config("lite")
    workers = 1 if mode.startswith("stream1") else 0
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, num_workers=workers, seed=0))
    if mode == "disk":
        ssc, _, _ = datasets(cfg, find_samples(start=__file__), train=True)
    else:
        from ..data.synthetic.stream import streaming_datasets

        ssc, _ = streaming_datasets(cfg, 0, reuse=2 if mode.endswith("r2") else 1)
    model = build_model(cfg, setting="III", seed=0)
    stamps: list[float] = []
    with tempfile.TemporaryDirectory() as d:
        training.train_stage(model, ssc, collate, cfg, setting="III", stage=1, steps=steps, out_dir=d,
                    device=torch.device("cpu"), progress=False, ckpt_every=10 ** 9,
                    on_step=lambda rec: stamps.append(time.perf_counter()))
    gaps = [1e3 * (b - a) for a, b in zip(stamps, stamps[1:])][3:]
    return {"mode": mode, "threads": chosen["threads"], "steps": steps,
            "prefetch": training.STREAM_PREFETCH if mode.startswith("stream1") else None, "median_ms": statistics.median(gaps),
            "mean_ms": statistics.fmean(gaps), "max_ms": max(gaps)}


def _key(mode: str, depth: int | None) -> str:
    """A run's summary key: the mode, or "mode@depth" when prefetch depths are compared."""
    return mode if depth is None else f"{mode}@{depth}"


def run(steps: int = 48, rounds: int = 2, modes=MODES, prefetch=(None,)) -> dict:
    """Every (mode, prefetch) in a fresh process, in turn, ``rounds`` times; the load before and
    after. Keys of the summaries: the mode, or "mode@prefetch" when prefetch depths are given."""
    if steps < 6:
        raise ValueError(f"--steps must be >= 6 (three warm-up gaps are dropped), got {steps}")
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise ValueError(f"--modes must be some of {', '.join(MODES)}, got {modes}")
    if any(d is not None and d < 1 for d in prefetch):
        raise ValueError(f"--prefetch depths must be >= 1, got {prefetch}")
    out = {"load_before": list(os.getloadavg()), "runs": []}
    keys = [_key(mode, depth) for mode in modes for depth in prefetch]
    for _ in range(rounds):
        for mode in modes:
            for depth in prefetch:
                cmd = [sys.executable, "-m", "ocsop_lite.bench.pipeline", "--child", mode, "--steps", str(steps)]
                if depth is not None:
                    cmd += ["--prefetch", str(depth)]
                p = subprocess.run(cmd, capture_output=True, text=True)
                if p.returncode != 0:
                    raise RuntimeError(f"pipeline benchmark, mode {mode}: exit {p.returncode}\n{p.stderr[-2000:]}")
                r = json.loads(p.stdout.strip().splitlines()[-1])
                r["key"] = _key(mode, depth)
                out["runs"].append(r)
    out["load_after"] = list(os.getloadavg())
    out["median_ms"] = {k: statistics.median(r["median_ms"] for r in out["runs"] if r["key"] == k) for k in keys}
    out["mean_ms"] = {k: statistics.fmean(r["mean_ms"] for r in out["runs"] if r["key"] == k) for k in keys}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ocsop_lite.bench.pipeline", description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=48)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", default=None, help="write the result here")
    ap.add_argument("--modes", nargs="+", default=list(MODES), help=f"some of {', '.join(MODES)}")
    ap.add_argument("--prefetch", nargs="+", type=int, default=None,
                    help="the stream worker's depths to compare (default: the package's STREAM_PREFETCH)")
    ap.add_argument("--child", default=None, choices=MODES, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(_child(a.child, a.steps, a.prefetch[0] if a.prefetch else None)))
        return 0
    try:
        res = run(a.steps, a.rounds, tuple(a.modes), tuple(a.prefetch) if a.prefetch else (None,))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for m, v in res["median_ms"].items():
        print(f"{m:10s} {v:8.1f} ms a step (median), {res['mean_ms'][m]:8.1f} (mean)")
    if a.json:
        from ..io_utils import atomic_write_text

        atomic_write_text(a.json, json.dumps(res, indent=1) + "\n")
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
