"""The CPU thread policy: how many intra-op threads torch uses, and how idle OpenMP threads wait.

Why this exists (measured, docs/benchmarks.md "Thread policy"): torch's OpenMP threads meet at
a barrier after every parallel region. By default an idle thread *spins* there, so when a
2-core machine also runs a browser, a second notebook kernel or a CI job, the thread that was
descheduled holds up the others while they burn the CPU it needs: a lite training step went
from 0.35 s to 17 s beside two busy processes.

The policy (we chose it from that measurement; the paper has nothing to say here):
  * ``OMP_WAIT_POLICY=PASSIVE``: idle OpenMP threads sleep instead of spinning. libgomp reads
    it once, when torch is imported, so ``apply_wait_policy()`` must run before ``import torch``
    (the CLI does it first thing; a notebook's first cell sets it before importing torch).
    A value the user set is never overwritten.
  * The intra-op thread count: ``--threads N`` or ``OMP_NUM_THREADS`` when given, else the
    CPUs that are free when the run starts (``free_cpus``: CPUs this process may use minus the
    other runnable tasks, from ``/proc/loadavg``), at least 1, and for the ``lite`` preset at
    most ``LITE_THREADS`` = 1 (the CLI passes ``cap``): measured on the quiet 2-core machine
    (docs/benchmarks.md, "Threads for lite"), 30 stage-1 steps of ``train`` took 19.8 s as a
    whole process with 1 thread and 25.8 s with 2 (ratio 0.77, 0.76-0.79 over 4 pairs), a lite
    forward 130 against 204 ms: the lite convolutions (4-96 channels, batch 1) are too narrow
    for a second thread to pay for its synchronisation, and the demo's stream worker gets the
    other core. ``full`` keeps every free CPU.  ``bench --preset lite`` follows the same rule
    (it measures what a lite run gets; its ``full`` block uses the full preset's count).

The native thread pools (``limit_native_pools``, measured in docs/benchmarks.md, "Data off the
critical path"): torch's count does not reach numpy's OpenBLAS or OpenCV, which start a thread
per CPU of their own. Making 12 lite stream frames (one torch thread) they took 17 % more CPU
than with one thread each (9.1 against 7.8 CPU seconds, for 7.4 against 7.8 s of wall time):
CPU that a stream worker takes from the core of the training process beside it (a stage-1 step
fed by the worker, each scene used twice: 316-322 against 372-390 ms, means of 48 steps, this
and last round's code). ``configure`` limits both to the intra-op count; every DataLoader
worker of ``training.batches`` runs BLAS on one (as torch does for its own ops there) and keeps
the training process's OpenCV count (``worker_init`` says why). The numbers do not change: 16 streamed lite frames and 2 full-size
frames came out byte for byte the same with one BLAS thread and with two.

The allocator (``tune_allocator``, measured in docs/benchmarks.md, "Allocator"): glibc hands every
block above its mmap threshold (dynamic, from 128 KiB) to the kernel and back on free, so each lite
forward maps, zero-fills and unmaps its 2-21 MiB activations again. ``OCSOP_MALLOC=reuse`` (the
default) raises the threshold to glibc's maximum (32 MiB on 64-bit) and the trim threshold to
1 GiB, so freed blocks are reused; ``OCSOP_MALLOC=glibc`` leaves glibc's settings alone. Other C
libraries: nothing changes.

Standard library only: it must be importable before torch.
"""
from __future__ import annotations

import ctypes
import operator
import os

WAIT_POLICY_ENV = "OMP_WAIT_POLICY"


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask), else ``os.cpu_count()``."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def runnable_others() -> int | None:
    """Runnable tasks on the machine other than the reading one (``/proc/loadavg`` field 4), or None."""
    try:
        with open("/proc/loadavg") as f:
            running = int(f.read().split()[3].split("/")[0])
    except (OSError, ValueError, IndexError):
        return None
    return max(0, running - 1)


def free_cpus() -> int:
    """Usable CPUs minus the other runnable tasks right now, at least 1."""
    n, others = usable_cpus(), runnable_others()
    return n if others is None else max(1, n - others)


def apply_wait_policy(policy: str = "PASSIVE") -> str:
    """Set ``OMP_WAIT_POLICY`` unless the user already did; returns the value in force.
    Has an effect only before ``import torch`` (libgomp reads it when it loads)."""
    return os.environ.setdefault(WAIT_POLICY_ENV, policy)


LITE_THREADS = 1     # the lite preset's default cap (module docstring: measured)


def choose_threads(requested: int | None = None, cap: int | None = None) -> tuple[int, str]:
    """(thread count, where it came from): ``requested`` > ``OMP_NUM_THREADS`` > free CPUs,
    the last at most ``cap`` when given (the lite preset's ``LITE_THREADS``)."""
    if requested is not None:
        if int(requested) < 1:
            raise ValueError(f"--threads must be >= 1, got {requested}")
        return int(requested), "--threads"
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) >= 1:
        return int(env), "OMP_NUM_THREADS"
    n = free_cpus()
    source = f"free CPUs ({usable_cpus()} usable, {runnable_others()} other runnable tasks)"
    if cap is not None and n > cap:
        return max(1, int(cap)), source + f", at most {cap} for the lite preset"
    return n, source


def configure(requested: int | None = None, cap: int | None = None) -> dict:
    """Apply the policy to torch (imported here) and to the native pools (``limit_native_pools``);
    returns what was chosen, for logs and JSON."""
    apply_wait_policy()
    import torch

    n, source = choose_threads(requested, cap)
    torch.set_num_threads(n)
    return {"threads": torch.get_num_threads(), "source": source,
            "wait_policy": os.environ.get(WAIT_POLICY_ENV, ""), "native_pools": limit_native_pools(n)}


def limit_native_pools(n: int) -> dict:
    """Limit numpy's BLAS (every loaded BLAS library, through threadpoolctl) and OpenCV's
    ``parallel_for`` to ``n`` threads; returns {pool: threads now} for logs and JSON (module
    docstring).  torch's own pool is ``torch.set_num_threads``'s."""
    try:
        count = operator.index(n)                           # int or numpy integer, not 1.5 or "2"
    except TypeError:
        count = 0
    if isinstance(n, bool) or count < 1:
        raise ValueError(f"native thread pools: expected a thread count >= 1, got {n!r}")
    n = count
    import cv2
    import threadpoolctl

    threadpoolctl.threadpool_limits(limits=n, user_api="blas")         # stays in force (not a with-block)
    cv2.setNumThreads(n)
    blas = [p["num_threads"] for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"]
    return {"blas": max(blas) if blas else None, "opencv": cv2.getNumThreads()}


def worker_init(worker_id: int) -> None:
    """``DataLoader(worker_init_fn=...)``: numpy's BLAS on one thread in a worker process (torch
    already runs its own ops there on one).  OpenCV keeps the count the worker inherited from the
    training process (``configure``'s: 1 for the lite preset): a forked child must not resize
    OpenCV's pool once the parent has used it, ``cv2.setNumThreads`` then waits forever for the
    parent's pool threads, which the child does not have (tested)."""
    import threadpoolctl

    threadpoolctl.threadpool_limits(limits=1, user_api="blas")


MALLOC_ENV = "OCSOP_MALLOC"
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3          # glibc's mallopt parameter numbers (malloc.h)
MMAP_THRESHOLD_MAX = 4 * 1024 * 1024 * ctypes.sizeof(ctypes.c_long)   # glibc's DEFAULT_MMAP_THRESHOLD_MAX
TRIM_THRESHOLD = 1 << 30


def tune_allocator(mode: str | None = None) -> str:
    """Apply the allocator policy (module docstring); returns what is in force, for logs and JSON.
    ``mode``: "reuse" or "glibc" (default: ``OCSOP_MALLOC``, else "reuse")."""
    mode = (mode or os.environ.get(MALLOC_ENV, "") or "reuse").strip().lower()
    if mode == "glibc":
        return "glibc defaults (OCSOP_MALLOC=glibc)"
    if mode != "reuse":
        raise ValueError(f"{MALLOC_ENV}={mode!r}: expected 'reuse' or 'glibc'")
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return "unchanged (not glibc)"
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    if mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX) != 1 or mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) != 1:
        return "unchanged (mallopt refused)"
    return f"reuse (mmap threshold {MMAP_THRESHOLD_MAX >> 20} MiB, trim threshold {TRIM_THRESHOLD >> 20} MiB)"

