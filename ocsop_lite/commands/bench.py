"""``python -m ocsop_lite bench [--preset lite|full] [--device cpu|cuda] [--json OUT] [--quick] [--skip-full] [--markdown OUT]``

Speed, memory and the distance to the machine's own limits of the model ``build_model``
builds, per stage (EDD, lifting, U-Net, detection head, NMS, fusion) and in total, with
the main- and object-branch figures the docs quote; see the package ``ocsop_lite.bench``
(``ocsop_lite/bench/__init__.py``) for what is measured and how. This file is argparse and
printing only: it prints a summary; ``--json OUT`` writes the whole result as one JSON
object (atomically). It is a benchmark, not a test: it asserts nothing about time.
``--quick`` (one repetition, small ceilings and references, grid scale 4 only) is what CI
runs so that the command cannot rot.
"""
from __future__ import annotations

import json
import math
import sys

from ..errors import UserError
from ..io_utils import atomic_write_text


def add_arguments(parser) -> None:
    parser.add_argument("--preset", choices=["lite", "full"], default="lite", help="named preset (default lite)")
    parser.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where to run (default cpu)")
    parser.add_argument("--json", metavar="OUT", default=None, help="write the result as one JSON object to OUT")
    parser.add_argument("--markdown", metavar="OUT", default=None, help="write the figures as Markdown tables to OUT")
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: one repetition, small ceilings and references, scale 4 only")
    parser.add_argument("--skip-full", action="store_true", help="skip the full-preset forward pass (many seconds)")
    parser.add_argument("--reps", type=int, default=None, help="timed repetitions per measurement (default 7, quick 1)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: OMP_NUM_THREADS if set, else the CPUs free at start; see ocsop_lite/threads.py)")
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast for the timed passes (CUDA, or a CPU with AMX / AVX-512-BF16)")


def _clean(x):
    """JSON has no NaN/inf: write them as null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def run(args) -> int:
    from ..bench import markdown, run_benchmark, summary_lines

    if args.reps is not None and args.reps < 1:
        raise UserError(f"--reps must be >= 1, got {args.reps}")
    if args.threads is not None and args.threads < 1:
        raise UserError(f"--threads must be >= 1, got {args.threads}")
    res = run_benchmark(preset=args.preset, device=args.device, quick=args.quick, skip_full=args.skip_full,
                        reps=args.reps, threads=args.threads, bf16=args.bf16,
                        log=lambda msg: print(f"[bench] {msg}", file=sys.stderr, flush=True))
    res["thread_policy"]["chosen"] = getattr(args, "thread_policy", None)    # the CLI's choice and its source
    for line in summary_lines(res):
        print(line)
    if args.json:
        atomic_write_text(args.json, json.dumps(_clean(res), indent=1) + "\n")
        print(f"wrote {args.json}")
    if args.markdown:
        atomic_write_text(args.markdown, markdown(res))
        print(f"wrote {args.markdown}")
    return 0
