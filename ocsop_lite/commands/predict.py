"""``python -m ocsop_lite predict``: a SemanticKITTI prediction tree from a checkpoint.

Writes ``OUT/sequences/SS/predictions/NNNNNN.label`` (uint16 raw ids, learning_map_inv
applied, 256x256x32) for every frame with an image under ROOT (or the ``--sequences``
named): a valid benchmark submission. Images of any real KITTI size are cropped to
1220x370 top-left first. The model's conv -> BatchNorm pairs are folded into single convs
first (``model/fold.py``; the same outputs to float rounding, tests/test_fast_kernels.py);
``--no-fold`` keeps them.
"""
from __future__ import annotations

from .common import add_threads_argument


def add_arguments(p) -> None:
    p.add_argument("--checkpoint", required=True, help="a stage checkpoint (stage1.pt / stage3.pt)")
    p.add_argument("--root", required=True, help="SemanticKITTI root (with sequences/)")
    p.add_argument("--out", required=True, help="prediction root to write")
    p.add_argument("--sequences", nargs="+", default=None, help="sequences to predict (default: all with images)")
    p.add_argument("--ext-depth", default=None, metavar="FOLDER",
                   help="setting IV: external depth maps in sequences/SS/FOLDER/NNNNNN.png")
    p.add_argument("--device", default="auto")
    p.add_argument("--no-fold", action="store_true",
                   help="keep the BatchNorms (default: folded into their convolutions, model/fold.py; same outputs)")
    add_threads_argument(p)
    p.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    from pathlib import Path

    from ..data.dataset import SemanticKITTIDataset, collate
    from ..data.semantic_kitti import list_frames
    from ..errors import UserError
    from ..inference import write_prediction_tree
    from ..runtime import resolve_device
    from ..checkpoint import model_from_checkpoint

    from ..model.fold import fold_batchnorm

    model, cfg, ck = model_from_checkpoint(args.checkpoint, device="cpu")   # refused before anything else
    if not args.no_fold:
        model = fold_batchnorm(model)             # eval mode: conv -> BN pairs become one conv (same function)
    root = Path(args.root)
    if (root / "semantic_kitti" / "sequences").is_dir():
        root = root / "semantic_kitti"
    if not (root / "sequences").is_dir():
        raise UserError(f"--root {args.root}: no sequences/ folder (expected a SemanticKITTI root)")
    device = resolve_device(args.device)
    model.to(device)
    seqs = args.sequences or sorted({s for s, _ in list_frames(root)})
    ds = SemanticKITTIDataset(root, cfg, split=list(seqs), require_label=False, ext_depth=args.ext_depth)
    if len(ds) == 0:
        raise UserError(f"--root {root}: no frames with an image in sequences {seqs}")
    n = write_prediction_tree(model, ds, collate, cfg, args.out, device=device, progress=not args.no_progress)
    print(f"wrote {n} prediction files under {Path(args.out) / 'sequences'} "
          f"(setting {ck['setting']}, stage {ck['stage']}, {cfg.preset} preset)")
    return 0
