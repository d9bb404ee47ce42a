"""The thread policy (ocsop_lite/threads.py): precedence of --threads / OMP_NUM_THREADS / free
CPUs, the wait policy never overriding the user's, bad values refused."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ocsop_lite import threads as T

REPO = Path(__file__).resolve().parents[1]


def test_precedence(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert T.choose_threads(5) == (5, "--threads")
    assert T.choose_threads(None) == (3, "OMP_NUM_THREADS")
    monkeypatch.delenv("OMP_NUM_THREADS")
    n, source = T.choose_threads(None)
    assert 1 <= n <= T.usable_cpus() and source.startswith("free CPUs")
    with pytest.raises(ValueError, match="--threads must be >= 1"):
        T.choose_threads(0)


def test_lite_cap_applies_to_the_free_cpu_default_only(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(T, "free_cpus", lambda: 4)
    assert T.choose_threads(None)[0] == 4
    n, source = T.choose_threads(None, cap=T.LITE_THREADS)
    assert n == T.LITE_THREADS == 1 and "at most 1 for the lite preset" in source
    monkeypatch.setattr(T, "free_cpus", lambda: 1)
    assert T.choose_threads(None, cap=2) == (1, T.choose_threads(None)[1])     # below the cap: unchanged
    assert T.choose_threads(3, cap=1) == (3, "--threads")                       # the user's count wins
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert T.choose_threads(None, cap=1) == (2, "OMP_NUM_THREADS")


def test_free_cpus_counts_other_runnable_tasks(monkeypatch):
    monkeypatch.setattr(T, "usable_cpus", lambda: 4)
    for others, free in ((None, 4), (0, 4), (1, 3), (3, 1), (9, 1)):
        monkeypatch.setattr(T, "runnable_others", lambda o=others: o)
        assert T.free_cpus() == free


def test_wait_policy_keeps_the_users_choice(monkeypatch):
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    assert T.apply_wait_policy() == "ACTIVE"
    monkeypatch.delenv("OMP_WAIT_POLICY")
    assert T.apply_wait_policy() == "PASSIVE" and os.environ["OMP_WAIT_POLICY"] == "PASSIVE"


def test_cli_refuses_zero_threads():
    r = subprocess.run([sys.executable, "-m", "ocsop_lite", "predict", "--threads", "0", "--checkpoint", "x.pt",
                        "--root", ".", "--out", "p"], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and r.stderr.strip() == "error: --threads must be >= 1, got 0"


_HEAP_PROBE = r"""
import ctypes, sys
from ocsop_lite import threads
print(threads.tune_allocator(sys.argv[1]))
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
addr = libc.malloc(16 << 20)                        # 16 MiB: above glibc's default mmap threshold
heap = [l.split()[0] for l in open("/proc/self/maps") if l.rstrip().endswith("[heap]")]
lo, hi = (int(x, 16) for x in heap[0].split("-")) if heap else (0, 0)
print("heap" if lo <= addr < hi else "mmap")
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt and /proc/self/maps")
def test_allocator_policy_moves_large_blocks_to_the_reused_heap():
    """glibc's default maps a 16 MiB block on its own (unmapped again on free); with the
    policy it comes from the heap, where freed blocks are reused."""
    out = {}
    for mode in ("glibc", "reuse"):
        r = subprocess.run([sys.executable, "-c", _HEAP_PROBE, mode], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr[-2000:]
        out[mode] = r.stdout.split()
    assert out["glibc"][-1] == "mmap" and out["glibc"][0] == "glibc"
    assert out["reuse"][-1] == "heap" and out["reuse"][0] == "reuse"
    with pytest.raises(ValueError, match="OCSOP_MALLOC"):
        from ocsop_lite import threads
        threads.tune_allocator("jemalloc")


def test_cli_caps_every_lite_command_bench_included(monkeypatch):
    """bench measures what a lite run gets: the lite cap reaches it as it reaches train."""
    from ocsop_lite.cli import main

    seen = []
    real = T.configure
    monkeypatch.setattr(T, "configure", lambda req=None, cap=None: seen.append(cap) or real(req, cap))
    for argv in (["bench", "--preset", "lite", "--reps", "0"], ["bench", "--preset", "full", "--reps", "0"]):
        assert main(argv) == 2                                            # refused after the policy was applied
    assert seen == [T.LITE_THREADS, None]


_POOLS_PROBE = r"""
import json
import cv2, numpy as np, threadpoolctl, torch
from ocsop_lite import threads
from ocsop_lite.training import batches

def pools():
    blas = sorted({p["num_threads"] for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"})
    return {"blas": blas, "opencv": cv2.getNumThreads(), "torch": torch.get_num_threads()}

class Probe(torch.utils.data.Dataset):
    def __len__(self):
        return 4
    def __getitem__(self, i):
        cv2.resize(img, (500, 500), interpolation=cv2.INTER_AREA)     # as the stream's frames do
        return pools()

threadpoolctl.threadpool_limits(limits=3, user_api="blas")          # not the default count of any pool here
cv2.setNumThreads(3)
before = pools()
chosen = threads.configure(2)
after = pools()
threads.limit_native_pools(np.int64(2))                               # a numpy integer is a count too
img = np.random.default_rng(0).random((2000, 2000, 3), dtype=np.float32)
for _ in range(3):
    cv2.resize(img, (500, 500), interpolation=cv2.INTER_AREA)         # OpenCV's pool now has threads
np.ones((400, 400)) @ np.ones((400, 400))                               # and OpenBLAS's
_, item = next(batches(Probe(), 1, seed=0, stage=1, start_step=0, collate=lambda items: items[0], num_workers=2))
print(json.dumps({"before": before, "chosen": chosen["native_pools"], "after": after, "worker": item}))
"""


def test_native_pools_follow_the_policy_and_workers_get_one():
    """configure(n) limits numpy's BLAS and OpenCV to n threads (they start one per CPU of their
    own); a DataLoader worker of training.batches runs BLAS on one, as torch's own ops, and keeps
    OpenCV's count: forked after the parent used OpenCV's pool, a worker that resized it would
    wait forever (the probe then times out)."""
    import json

    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    r = subprocess.run([sys.executable, "-c", _POOLS_PROBE], capture_output=True, text=True, cwd=REPO, env=env,
                       timeout=90)                            # a worker stuck on OpenCV's pool fails here
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["before"]["blas"] == [3] and got["before"]["opencv"] == 3
    assert got["chosen"] == {"blas": 2, "opencv": 2}
    assert got["after"]["blas"] == [2] and got["after"]["opencv"] == 2 and got["after"]["torch"] == 2
    assert got["worker"] == {"blas": [1], "opencv": 2, "torch": 1}


def test_native_pools_refuse_a_bad_count():
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="native thread pools: expected a thread count >= 1"):
            T.limit_native_pools(bad)
