"""Pieces the subcommands share: data-root resolution, config from flags, DDP set-up."""
from __future__ import annotations

import os
from pathlib import Path

from ..config import get_config, parse_overrides
from ..errors import UserError


def add_config_arguments(p) -> None:
    p.add_argument("--preset", choices=["lite", "full"], default="lite", help="named preset (default lite)")
    p.add_argument("--scale", type=int, choices=[1, 2, 4], default=None,
                   help="output-grid divisor of 256x256x32 (overrides the preset's)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                   help="override one config field, e.g. --set train.lr=3e-4 (repeatable)")


def config_from_args(args):
    try:
        cfg = get_config(args.preset, scale=args.scale)
        return parse_overrides(cfg, args.set)
    except (KeyError, ValueError) as e:
        raise UserError(str(e)) from None


def resolve_roots(data, det_data=None) -> tuple[Path | None, Path | None]:
    """(SemanticKITTI root, KITTI-object root) from ``--data`` (and ``--det-data``).

    ``data`` may be a make-data output (holding ``semantic_kitti/`` and ``kitti_object/``)
    or a SemanticKITTI root (holding ``sequences/``). Without a KITTI-object root, stage 2
    uses the boxes stored next to the SemanticKITTI frames (``label_2/``) when there are any.
    """
    data = Path(data)
    if not data.exists():
        raise UserError(f"--data {data}: no such folder")
    if (data / "sequences").is_dir():
        ssc = data
    elif (data / "semantic_kitti" / "sequences").is_dir():
        ssc = data / "semantic_kitti"
    else:
        ssc = None
    det = None
    if det_data is not None:
        det = Path(det_data)
        if not (det / "training").is_dir():
            raise UserError(f"--det-data {det}: expected a KITTI-object root with training/")
    elif (data / "kitti_object" / "training").is_dir():
        det = data / "kitti_object"
    elif (data / "training").is_dir():
        det = data
    if ssc is None and det is None:
        raise UserError(f"--data {data}: expected sequences/ (SemanticKITTI), semantic_kitti/ + "
                        "kitti_object/ (make-data output) or training/ (KITTI object)")
    return ssc, det


def distributed_env() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) without it."""
    return (int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)),
            int(os.environ.get("LOCAL_RANK", 0)))
