"""``python -m ocsop_lite make-data``: write the synthetic street data set (issue 3).

Writes, for the same scenes, a SemanticKITTI tree and a KITTI-object tree::

    OUT/semantic_kitti/sequences/SS/{calib.txt, poses.txt, image_2/, voxels/, depth/, label_2/, velodyne/}
    OUT/kitti_object/training/{image_2, label_2, calib, velodyne}/NNNNNN.*,  OUT/kitti_object/ImageSets/{train,val}.txt
    OUT/synthetic_stats.json     class frequencies, object counts, timings of this run

Train frames fill sequences 00-07, 09, 10 (``--frames-per-sequence`` each), val frames go to
sequence 08, as SemanticKITTI's split.  Frames are generated in parallel (one process per
worker, one random stream per frame: the same seed gives byte-identical files for any number
of workers).  A frame is complete when its image exists (images are written last).

We chose: poses.txt holds the identity for every frame, because every frame is an independent
scene (there is no shared world to accumulate scans in); the visibility masks were computed
from the frame's own simulated drive.
"""
from __future__ import annotations

import json
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from ..errors import UserError


def add_arguments(p):
    p.add_argument("--out", required=True, help="output folder (created); gets semantic_kitti/ and kitti_object/")
    p.add_argument("--frames", type=int, default=100, help="train frames (default 100)")
    p.add_argument("--val-frames", type=int, default=None, help="val frames in sequence 08 (default frames // 5)")
    p.add_argument("--frames-per-sequence", type=int, default=100,
                   help="train frames per sequence before the next train sequence starts (default 100)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0); same seed -> same bytes")
    p.add_argument("--workers", type=int, default=None, help="processes (default: min(2, CPUs))")
    p.add_argument("--gallery", default=None, help="also draw a gallery of the first frames into this PNG")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=out, prefix=".write_test.")
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise UserError(f"--out {out}: cannot write there ({e.strerror or e})") from None


def run(args) -> int:

    val = args.frames // 5 if args.val_frames is None else args.val_frames
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    workers = args.workers if args.workers is not None else min(2, os.cpu_count() or 1)
    if workers < 1:
        raise UserError(f"--workers must be >= 1, got {workers}")
    out = Path(args.out)
    _check_writable(out)
    try:
        stats = make_dataset(out, frames=args.frames, val_frames=val, seed=args.seed,
                             frames_per_sequence=args.frames_per_sequence, workers=workers, progress=not args.quiet)
    except ValueError as e:
        raise UserError(str(e)) from None
    if not args.quiet:
        print(f"wrote {stats['frames']} frames to {out} ({stats['seconds_per_frame_generate']:.2f} s/frame to generate, "
              f"{stats['seconds_per_frame_write']:.2f} s to write, per worker)")
    if args.gallery:
        from ..data.synthetic_gallery import draw_gallery
        draw_gallery(out, args.gallery)
    return 0


def make_dataset(out, *, frames: int, val_frames: int, seed: int = 0, frames_per_sequence: int = 100,
                 workers: int | None = None, progress: bool = True) -> dict:
    """Write ``frames`` train and ``val_frames`` val frames into ``out`` (both trees); returns the stats.

    Frames are independent (one random stream per frame), so they are generated in parallel
    across ``workers`` processes and the files are byte-identical for any worker count.
    """
    from ..data import kitti_object as ko
    from ..data import semantic_kitti as sk
    from ..data import synthetic as S
    from ..io_utils import atomic_write_text

    specs = S.plan_frames(frames, val_frames, frames_per_sequence)
    workers = workers if workers is not None else min(2, os.cpu_count() or 1)
    out = Path(out)
    root = out / "semantic_kitti"
    for seq in sorted({s.sequence for s in specs}):
        sk.write_calib(sk.sequence_dir(root, seq) / "calib.txt", S.camera_for_sequence(seq).calib_txt())
        n = sum(1 for s in specs if s.sequence == seq)
        eye = "1 0 0 0 0 1 0 0 0 0 1 0\n"
        atomic_write_text(sk.sequence_dir(root, seq) / "poses.txt", eye * n)

    results = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(specs), desc="make-data", unit="frame")
    try:
        if workers == 1:
            for spec in specs:
                results.append(S.write_frame(out, spec, seed))
                if bar:
                    bar.update(1)
        else:
            with ProcessPoolExecutor(max_workers=workers) as ex:
                futs = [ex.submit(S.write_frame, out, spec, seed) for spec in specs]
                try:
                    for fu in as_completed(futs):
                        results.append(fu.result())
                        if bar:
                            bar.update(1)
                except BaseException:
                    for fu in futs:
                        fu.cancel()
                    raise
    finally:
        if bar:
            bar.close()
    obj = out / "kitti_object"
    ko.write_image_set(obj / "ImageSets" / "train.txt", [s.object_id for s in specs if s.split == "train"])
    ko.write_image_set(obj / "ImageSets" / "val.txt", [s.object_id for s in specs if s.split == "val"])
    stats = summarise(results)
    atomic_write_text(out / "synthetic_stats.json", json.dumps(stats, indent=1) + "\n")
    return stats


def summarise(results) -> dict:
    from ..classes import CLASS_NAMES

    cv = np.sum([r["counts_valid"] for r in results], axis=0)
    ca = np.sum([r["counts_all"] for r in results], axis=0)
    ob = np.sum([r["objects"] for r in results], axis=0)
    n = len(results)
    return {
        "frames": n,
        "percent_of_nonempty_valid_voxels": {CLASS_NAMES[c]: round(100 * float(cv[c]) / max(cv[1:].sum(), 1), 3)
                                             for c in range(1, 20)},
        "percent_of_nonempty_voxels": {CLASS_NAMES[c]: round(100 * float(ca[c]) / max(ca[1:].sum(), 1), 3)
                                       for c in range(1, 20)},
        "objects_in_view_per_frame": {CLASS_NAMES[c]: round(float(ob[c]) / max(n, 1), 2) for c in range(1, 9)},
        "invalid_fraction": round(float(np.mean([r["invalid"] for r in results])), 4),
        "occluded_fraction": round(float(np.mean([r["occluded"] for r in results])), 4),
        "seconds_per_frame_generate": float(np.mean([r["t_generate"] for r in results])),
        "seconds_per_frame_write": float(np.mean([r["t_write"] for r in results])),
    }
