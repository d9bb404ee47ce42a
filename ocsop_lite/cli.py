"""The command line: ``python -m ocsop_lite SUBCOMMAND ...`` (``--help`` on each).

Each subcommand lives in ``ocsop_lite/commands/<name>.py`` with two functions,
``add_arguments(parser)`` and ``run(args) -> int``; this file only lists them.
Errors a user can act on (``UserError``) print one line and exit with status 2.

Threads: before anything imports torch, ``threads.apply_wait_policy()`` makes idle OpenMP
threads sleep instead of spin (``OMP_WAIT_POLICY=PASSIVE`` unless you set it), and commands
that run torch take ``--threads N`` (default: ``OMP_NUM_THREADS`` if set, else the CPUs free
at start). See ``ocsop_lite/threads.py`` and docs/benchmarks.md for the measurement.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from . import threads
from .errors import UserError

# (name, module under ocsop_lite.commands, one-line help)
COMMANDS = [
    ("demo", "demo", "the main job: make data, train stage 1 once and branch settings I and III from it, evaluate on both grids, write a report"),
    ("make-data", "make_data", "write a synthetic data set in SemanticKITTI + KITTI-object layout"),
    ("inspect", "inspect", "print what a SemanticKITTI or KITTI-object frame holds"),
    ("train", "train", "train the three stages (or one) of a setting"),
    ("predict", "predict", "write a SemanticKITTI prediction tree from a checkpoint"),
    ("evaluate", "evaluate", "score a SemanticKITTI prediction tree against ground truth"),
    ("ablation", "ablation", "the controlled ablation of the paper's Table II (arms branched from one stage 1 per seed)"),
    ("bench", "bench", "speed, memory and the distance to the machine's limits"),
    ("convert-checkpoint", "convert_checkpoint", "rewrite a trusted older checkpoint in the code-free format"),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m ocsop_lite",
        description="OC-SOP: semantic occupancy prediction from one camera image, with an object-centric "
                    "detection branch (see README.md). Each command has --help.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module, help_ in COMMANDS:
        mod = importlib.import_module(f"ocsop_lite.commands.{module}")
        p = sub.add_parser(name, help=help_, description=help_)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    threads.apply_wait_policy()                   # before torch is imported (libgomp reads it once)
    try:
        allocator = threads.tune_allocator()      # freed activation blocks are reused, not unmapped
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 1
    try:
        if hasattr(args, "threads"):
            try:
                lite = getattr(args, "preset", None) == "lite"     # bench too: it measures what training runs
                args.thread_policy = dict(threads.configure(args.threads, threads.LITE_THREADS if lite else None),
                                          allocator=allocator)
            except ValueError as e:
                raise UserError(str(e)) from None
        return int(args._run(args) or 0)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
