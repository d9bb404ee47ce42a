"""Thread policies under load: a lite stage-1 training step (setting III, data_samples) run in a
fresh process per policy, on a quiet machine and beside 1 and 2 busy processes.

    python -m ocsop_lite.bench.threads [--steps 12] [--max-seconds 40] [--json OUT]

Each (policy, load) pair is a new Python process, because ``OMP_WAIT_POLICY`` only acts when
torch is imported. The busy processes are plain Python spin loops (one core each), started
before the child and killed after it. Per-step time is the median over the steps after two
warm-up steps (fewer when a step takes so long that ``--max-seconds`` ends the run).

Policies: ``spin2`` (torch's default: 2 threads, OpenMP threads spin while idle), ``one``
(1 thread), ``passive2`` (2 threads, ``OMP_WAIT_POLICY=PASSIVE``), ``auto`` (the package's
policy, ``ocsop_lite.threads``: passive waiting, threads = CPUs free at start).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

POLICIES = {
    "spin2": {"OMP_NUM_THREADS": "2", "OMP_WAIT_POLICY": "ACTIVE"},
    "one": {"OMP_NUM_THREADS": "1"},
    "passive2": {"OMP_NUM_THREADS": "2", "OMP_WAIT_POLICY": "PASSIVE"},
    "auto": {},
}


def _child(steps: int, max_seconds: float) -> dict:
    """Runs in the measured process: the package's thread policy, then lite stage-1 steps."""
    from .. import threads as T

    chosen = T.configure(None)
    import torch

    from ..config import get_config
    from ..data.dataset import SemanticKITTIDataset, collate
    from ..data.samples import find_samples
    from ..model.ocsop import build_model
    from ..training import configure_stage, optimiser, stage_loss

    cfg = get_config("lite")
    torch.manual_seed(0)
    root = find_samples(start=__file__) / "semantic_kitti"
    ds = SemanticKITTIDataset(root, cfg, split=["00", "08"], cache=True)
    model = build_model(cfg, "III").train()
    params = configure_stage(model, 1)
    opt = optimiser(cfg, params)
    times, t_end = [], time.perf_counter() + max_seconds
    for i in range(steps + 2):
        t0 = time.perf_counter()
        batch = collate([ds[i % len(ds)]])
        loss = stage_loss(model(batch, stage=1), batch, cfg, 1)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
        opt.step()
        times.append(time.perf_counter() - t0)
        if time.perf_counter() > t_end and len(times) >= 3:
            break
    timed = times[2:] if len(times) > 3 else times[1:]
    return {"step_ms": 1e3 * statistics.median(timed), "steps": len(timed), **chosen}


def _busy(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def measure(policies=tuple(POLICIES), loads=(0, 1, 2), steps: int = 12, max_seconds: float = 40.0,
            log=print) -> dict:
    """{policy: {load: {"step_ms", "steps", "threads", "wait_policy"}}} plus the ratios to quiet."""
    out: dict = {"load_before": list(os.getloadavg()), "cores": os.cpu_count(), "results": {}}
    for pol in policies:
        out["results"][pol] = {}
        for load in loads:
            env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
            env.update(POLICIES[pol])
            busy = _busy(load)
            try:
                time.sleep(1.0 if load else 0.0)           # let the spin loops show in /proc/loadavg
                r = subprocess.run([sys.executable, "-m", "ocsop_lite.bench.threads", "--child",
                                    "--steps", str(steps), "--max-seconds", str(max_seconds)],
                                   env=env, capture_output=True, text=True, timeout=max_seconds * 4 + 120)
            finally:
                for p in busy:
                    p.kill()
                for p in busy:
                    p.wait()
            if r.returncode != 0:
                raise RuntimeError(f"thread-policy child {pol}/{load} failed: {r.stderr[-2000:]}")
            res = json.loads(r.stdout.strip().splitlines()[-1])
            out["results"][pol][str(load)] = res
            log(f"{pol:9s} beside {load} busy: {res['step_ms']:8.1f} ms/step ({res['steps']} steps, "
                f"{res['threads']} threads, wait {res['wait_policy'] or 'default'})")
        quiet = out["results"][pol].get("0", {}).get("step_ms")
        if quiet:
            out["results"][pol]["ratio"] = {k: round(v["step_ms"] / quiet, 2)
                                            for k, v in out["results"][pol].items() if k != "0" and isinstance(v, dict)}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--max-seconds", type=float, default=40.0)
    p.add_argument("--policies", nargs="+", default=list(POLICIES), choices=list(POLICIES))
    p.add_argument("--loads", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if a.child:
        print(json.dumps(_child(a.steps, a.max_seconds)))
        return 0
    res = measure(a.policies, a.loads, a.steps, a.max_seconds)
    if a.json:
        from ..io_utils import atomic_write_text

        atomic_write_text(a.json, json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
