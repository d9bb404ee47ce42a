"""``python -m ocsop_lite ablation``: the controlled Table II (experiments.py): stage 1 once per
seed, the arms I, II, III (=SSC), III (=total), IV and the diagnostics I (no fusion), I (GT
boxes) branched from it; writes ``OUT/table2.md`` (mean ± std over seeds, both grids, the
verdict on the paper's order, the chain) and ``OUT/ablation.json`` (with the command and the
wall time)."""
from __future__ import annotations

from .common import add_config_arguments, config_from_args


def add_arguments(p) -> None:
    from ..experiments import ARMS

    p.add_argument("--data", help="make-data output (or a SemanticKITTI root); not with --merge")
    p.add_argument("--out", required=True)
    p.add_argument("--seeds", type=int, default=1, help="number of seeds (FIRST .. FIRST+N-1)")
    p.add_argument("--first-seed", type=int, default=0, metavar="FIRST",
                   help="first seed (default 0): one process per seed can run the seeds side by side")
    p.add_argument("--merge", nargs="+", metavar="DIR", default=None,
                   help="instead of training: combine the finished ablation.json of runs over disjoint seeds "
                        "(same preset, arms, steps and choices) into OUT/ablation.json and OUT/table2.md")
    p.add_argument("--arms", nargs="+", default=list(ARMS), choices=ARMS, metavar="ARM",
                   help=f"arms to run (default all: {', '.join(ARMS)}; quote names with spaces)")
    p.add_argument("--stream", action="store_true",
                   help="train on synthetic frames made on the fly (the synthetic world's stream)")
    p.add_argument("--no-official", action="store_true",
                   help="skip the 256x256x32 predict -> evaluate scores (lite grid only)")
    p.add_argument("--device", default="auto")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    add_config_arguments(p)


def run(args) -> int:
    from pathlib import Path

    from ..errors import UserError
    from ..experiments import ablation, merge_ablations
    from ..runtime import resolve_device

    if args.merge:
        merge_ablations(args.merge, args.out)
        print((Path(args.out) / "table2.md").read_text())
        return 0
    if not args.data:
        raise UserError("ablation needs --data (or --merge DIR ...)")
    if args.seeds < 1 or args.first_seed < 0:
        raise UserError("--seeds must be at least 1 and --first-seed at least 0")
    cfg = config_from_args(args)
    ablation(cfg, args.data, args.out, arms=tuple(args.arms),
             seeds=tuple(range(args.first_seed, args.first_seed + args.seeds)),
             device=resolve_device(args.device), progress=not args.no_progress, resume=args.resume,
             stream=args.stream, official=not args.no_official)
    print((Path(args.out) / "table2.md").read_text())
    return 0
