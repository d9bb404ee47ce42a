"""Fresh synthetic scenes on the fly: one training item in memory at the preset's resolution.

``make-data`` renders a frame at the camera's full resolution (1226 x 370 and up), voxelises
and scans it on the 256 x 256 x 32 grid and writes the SemanticKITTI / KITTI-object files;
``SemanticKITTIDataset`` then crops, area-resizes, min-pools and majority-downsamples them.
For the lite preset most of that work is thrown away again (the network sees 305 x 92 pixels
and the output grid).  This module builds the same batch item directly, from the stages
``frame.py`` makes public (``render_camera``, ``voxel_labels``, ``scan_lidar``,
``drive_visibility``, ``_kitti_objects``):

    render_item(cfg, seed, frame)      one frame as numpy arrays at the preset's resolution
    SyntheticStream(cfg, seed, ...)    frame 0, 1, 2, ... of stream ``seed`` as dataset items
    streaming_datasets(cfg, seed)      (SSC train stream, detection train stream) for ``training.train``

How one item is made, and how it differs from the same scene written and read back:

* Scene: ``generate_scene(frame_rng(seed, STREAM_INDEX_OFFSET + frame))`` with the camera of
  sequence ``TRAIN_SEQUENCES[frame % 10]`` (SemanticKITTI's train sequences, hence its mix of
  the real calibrations).  The offset keeps streamed scenes apart from every make-data frame
  of the same seed (train indices 0.., val indices 10 000 000..), so validating on a written
  val set never shows the model a training scene.
* Image: rendered directly at the network input (cfg.image.input_hw) of the top-left
  1220 x 370 crop, ``supersample`` x ``supersample`` rays a pixel (2 when the input is smaller
  than the crop), without the renderer's own edge rays at q > 1
  (``render.shade(supersample=False)``; at q = 1 the render is the on-disk one, edge rays
  included), prefiltered by a Gaussian of ``PREFILTER_SIGMA`` = 0.6 render pixels, then
  box-averaged (cv2.INTER_AREA by an integer factor).  The render projection is ``S @ P2`` with
  S = [[q/sx, 0, q/(2 sx) - 1/2], [0, q/sy, q/(2 sy) - 1/2], [0, 0, 1]] (``render_projection``),
  sx = 1220 / W_in, sy = 370 / H_in, q = supersample: render pixel (i, j) looks through the
  crop's continuous pixel ((i + 1/2) sx / q - 1/2, (j + 1/2) sy / q - 1/2), where cv2's area
  resize puts the centre of the samples it averages (tested); the Gaussian is symmetric and
  moves nothing.  The on-disk path averages sx * sy (16 at lite) full-resolution pixels, each
  with the renderer's edge rays (five rays a boundary pixel); we average q^2 = 4 rays.  Twelve
  frames (stream seed 0, frames 0-11) against the same scene rendered at full resolution,
  cropped and area-resized as the dataset does, in grey levels: mean |difference| 3.9-5.7
  (mean 4.89), 1.7-2.8 after a 5x5 box blur; high-frequency content (the std of image - its
  3x3 mean) 11.9-22.1 against 12.5-23.1 on disk.  With the edge rays as well
  (``cfg.train.stream_edge_rays``; the images, byte for byte, of docs/ablation/xeon_before_round15 and of the
  checkpoints shipped before round 17): 4.0-5.9 (4.82), 1.2-2.2, HF 14.3-27.0, at twice the camera's time
  (0.37 s against 0.20 s a frame, one core, medians of the twelve).  Without the prefilter: mean
  6.10, HF 22.5 (mean).  We chose the prefilter, because it gives the edge rays' mean difference
  to the disk frame at no cost and the disk frame's high frequencies; the edge rays keep the
  smaller blurred difference (1.6 against 2.3 in the mean).  q = 1 (with edge rays): 8.7-12.8;
  q = 3 without edge rays: 3.2-4.6 and 1.1-2.0 after the blur, at 0.9x the camera time of
  q = 2 with edge rays, 2x that of the default.
* Depth: the render's z (frame of Tr), quantised to 1/256 m as the depth PNG is, then the
  dataset's own min-pooling (``dataset.min_pool_depth``) of the q x q samples of a pixel.
* Target: ``voxel_labels`` at 0.2 m (the labels make-data writes), SemanticKITTI's
  line-of-sight visibility of the drive (``drive_visibility``) computed once on the *output*
  grid, then, at 0.2 m: every voxel of an unobserved output voxel unknown, the never-observed
  voxels (underground, inside solids: ``visibility.never_observed``) unknown, foliage
  penetration (``FOLIAGE_DEPTH_VOXELS``), as on disk; then the one majority downsampling of
  ``load_target`` (``fast_downsample_labels``: ``geometry.downsample_labels`` on 21 bins
  for the mixed blocks only, tested equal, about 10x faster).  The output-grid pass gets an empty label grid, so it
  excludes nothing and penetrates nothing itself.  On disk the free-space test is made per
  0.2 m voxel, so the two disagree on the rim of the unknown regions: over six frames 98.8 %
  of the output voxels agree at scale 2 (98.2 % at scale 4), 99.98 % (99.7 %) where both know
  the voxel, and the unknown share is within 0.1 points; ``tests/test_stream.py`` states the
  bounds.
  At grid.scale = 1 the stream calls ``drive_visibility`` on the 0.2 m grid with the labels,
  as make-data does (only the camera differs: the crop, not the whole image).
* Boxes: the KITTI label_2 objects of ``frame._kitti_objects`` (the same 0.01 rounding,
  DontCare beyond its depth, the camera-frame conversion read back by
  ``kitti_object.objects_to_lidar_boxes`` and ``dataset.boxes_in_volume``), with the
  visible-pixel threshold scaled to the render's pixel size; an object on that threshold, or
  visible only right of the 1220-pixel crop, can differ.
* Projection: ``dataset.projection`` of the full-resolution K = P2[:3, :3] and Tr: exactly the
  dataset's arrays (cached per camera).

We chose: one item per frame, no augmentation (the world itself is the randomness); the
val split stays on disk (written by ``make-data``), only training streams.  Cost (CPU seconds
per lite item, 128 x 128 x 16 grid, quiet 2-core AMD EPYC, one thread, medians of 12 frames,
alternating pairs of processes): round 14's code 0.60 a frame (0.53-0.77) against 0.79
(0.77-1.02) before it (edge rays, the slower casts); round 15's exact speed-ups (the same bytes)
0.45-0.53 (median 0.47) against 0.52-0.57 (0.55) for round 14's, five pairs, of which the camera
(``render_camera``: casting, shadows, shading) about 0.19-0.22 and the drive's visibility
0.15-0.19.  ``bench``: a stage-3 step and then a lite frame, back to back, five pairs a run:
the frame is 0.77, 0.78 and 0.82 of its step (medians of three runs; single pairs 0.72-0.96;
1.57 before round 14, about one after it; docs/benchmarks.md lists the runs).  So
``training.batches`` generates in DataLoader workers
(cfg.train.num_workers), each on one thread, numpy's BLAS included (``threads.worker_init``:
left at one thread per CPU it reached into the training process's core; OpenCV keeps the
training process's count, 1 for lite), and ``reuse`` trades fresh scenes for speed where a
frame costs more than a step.
"""
from __future__ import annotations

import math
import time
from collections import OrderedDict

import numpy as np
import torch

from ...config import FULL_DIMS, Config
from .. import dataset as D
from .. import kitti_object as ko
from . import frame as F
from . import visibility as V
from .cameras import Camera, camera_for_sequence
from .layout import frame_rng, generate_scene
from .shapes import VEGETATION
from .writer import TRAIN_SEQUENCES

STREAM_INDEX_OFFSET = 1 << 32        # RNG index of stream frame i: 2^32 + i (make-data uses 0.. and 10^7..)
STAGE_FRAMES = 1 << 28               # frames reserved per training stage of a unique stream
MIN_VISIBLE_FULL_PX = 5              # as frame._kitti_objects' min_visible, in full-resolution pixels
SEMANTIC_KITTI_TRAIN_FRAMES = 3834   # labelled train frames of SemanticKITTI: a stream's nominal epoch
PREFILTER_SIGMA = 0.6                # render pixels: the Gaussian before the area resize when edge rays are off


# --------------------------------------------------------------------------- pieces
def frame_camera(frame: int) -> tuple[str, Camera]:
    """Sequence and camera of stream frame ``frame``: the train sequences in turn."""
    seq = TRAIN_SEQUENCES[frame % len(TRAIN_SEQUENCES)]
    return seq, camera_for_sequence(seq)


def render_projection(P2: np.ndarray, cfg: Config, supersample: int) -> tuple[np.ndarray, int, int]:
    """(3, 4) projection of the render grid and its (W, H): the network input of the top-left
    crop times ``supersample`` (see the module docstring for S)."""
    H_in, W_in = cfg.image.input_hw
    q = int(supersample)
    sx, sy = cfg.image.crop_w / W_in, cfg.image.crop_h / H_in
    S = np.array([[q / sx, 0.0, 0.5 * q / sx - 0.5],
                  [0.0, q / sy, 0.5 * q / sy - 0.5],
                  [0.0, 0.0, 1.0]])
    return S @ np.asarray(P2, np.float64), W_in * q, H_in * q


def fast_downsample_labels(label: np.ndarray, factor: int, empty_threshold: float = 0.95) -> np.ndarray:
    """``geometry.downsample_labels`` for learning ids (0..19 and 255), about 10x faster: blocks of
    one value keep it (what the majority rule gives them; found by a running min and max over
    the block's s^3 strided sub-grids), the mixed ones (a tenth to a quarter) are counted on 21
    bins instead of 256.  (X, Y, Z) uint8 -> (X/f, Y/f, Z/f) uint8; tested equal."""
    label = np.asarray(label)
    if factor == 1:
        return label.astype(np.uint8, copy=True)
    X, Y, Z = label.shape
    s = int(factor)
    if X % s or Y % s or Z % s:
        raise ValueError(f"label volume {label.shape} is not divisible by {factor}")
    lab = np.ascontiguousarray(label, dtype=np.uint8)
    if np.count_nonzero(lab - np.uint8(20) < np.uint8(235)):                       # 20..254 (uint8 wraps)
        bad = (lab > 19) & (lab != 255)
        raise ValueError(f"fast_downsample_labels: learning ids are 0..19 or 255, got {np.unique(lab[bad])[:5]}")
    offsets = [(a, b, c) for a in range(s) for b in range(s) for c in range(s)]    # the s^3 voxels of a block
    lo = lab[0::s, 0::s, 0::s].copy()                                              # (X/s, Y/s, Z/s)
    hi = lo.copy()
    for a, b, c in offsets[1:]:
        sub = lab[a::s, b::s, c::s]                                                # (X/s, Y/s, Z/s) view
        np.minimum(lo, sub, out=lo)
        np.maximum(hi, sub, out=hi)
    out = lo.reshape(-1)                                                           # one-valued blocks: that value
    mixed = np.flatnonzero(lo != hi)                                               # (m,) flat block ids
    bi, rem = np.divmod(mixed, (Y // s) * (Z // s))
    bj, bk = np.divmod(rem, Z // s)
    first = (bi * (s * Y) + bj * s) * Z + bk * s                                   # (m,) the block's first voxel
    step = np.array([(a * Y + b) * Z + c for a, b, c in offsets], np.intp)         # (s^3,) its voxels from there
    to_bin = np.arange(256, dtype=np.intp)
    to_bin[255] = 20
    compact = to_bin[lab.reshape(-1)[first[:, None] + step[None, :]]]              # (m, s^3) in 0..20
    compact += (np.arange(len(mixed), dtype=np.intp) * 21)[:, None]
    counts = np.bincount(compact.ravel(), minlength=len(mixed) * 21).reshape(-1, 21)   # (m, 21)
    n0, n255 = counts[:, 0], counts[:, 20]
    empty_like = (n0 + n255) > empty_threshold * s ** 3
    majority = np.argmax(counts[:, 1:20], axis=1) + 1                               # smallest id on ties
    out[mixed] = np.where(empty_like, np.where(n0 > n255, 0, 255), majority)
    return lo


def penetrate_foliage_at(observed: np.ndarray, foliage: np.ndarray, steps: int) -> np.ndarray:
    """``visibility.penetrate_foliage`` with the foliage given sparsely: ``observed`` (X, Y, Z)
    bool, ``foliage`` (n,) flat C-order indices of the foliage voxels; each step observes the
    foliage voxels with an observed 6-neighbour (synchronously, as the dense version; tested
    equal).  Works on a copy with a one-voxel False border, so a neighbour is one index offset,
    and visits only the foliage voxels still unobserved.  Returns a new (X, Y, Z) array."""
    X, Y, Z = observed.shape
    Yp, Zp = Y + 2, Z + 2
    obs = np.zeros((X + 2, Yp, Zp), dtype=bool)                                    # (X+2, Y+2, Z+2)
    obs[1:-1, 1:-1, 1:-1] = observed
    flat = obs.reshape(-1)                                                          # a view
    foliage = np.asarray(foliage, np.int64)
    i, rem = np.divmod(foliage, Y * Z)
    j, k = np.divmod(rem, Z)
    todo = ((i + 1) * Yp + (j + 1)) * Zp + (k + 1)                                  # (n,) padded flat indices
    todo = todo[~flat[todo]]                                                        # foliage not yet observed
    offsets = (1, -1, Zp, -Zp, Yp * Zp, -Yp * Zp)                                   # the six neighbours
    for _ in range(steps):
        if not len(todo):
            break
        grow = flat[todo + offsets[0]]
        for off in offsets[1:]:
            grow |= flat[todo + off]
        flat[todo[grow]] = True                                                     # after all six: synchronous
        todo = todo[~grow]
    return obs[1:-1, 1:-1, 1:-1].copy()


def _check_int(name: str, v, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def default_supersample(cfg: Config) -> int:
    """2 when the network input is smaller than the crop (lite: 4x smaller), else 1 (full: the
    on-disk render itself)."""
    H_in, W_in = cfg.image.input_hw
    return 2 if (W_in < cfg.image.crop_w or H_in < cfg.image.crop_h) else 1


def render_item(cfg: Config, seed: int, frame: int, *, supersample: int | None = None, targets: bool = True,
                sensor: tuple[int, int] | None = None, edge_rays: bool | None = None) -> dict:
    """Stream frame ``frame`` of ``seed`` as numpy arrays at the preset's resolution:

    image (H_in, W_in, 3) uint8; depth (H_in, W_in) float32 (0 = none); labels (X, Y, Z) uint8
    learning ids of the output grid, 255 = unobserved (only with ``targets``); boxes (n, 7)
    float32 and box_labels (n,) int64 as the dataset returns them; sequence, camera, index (the
    RNG index), frame; timings (s).  The module docstring says how each differs from the
    on-disk frame.  ``supersample`` (None: ``default_supersample``) rays per pixel and axis;
    ``sensor`` (rows, cols) of the drive's line-of-sight sensor (None: the on-disk one);
    ``edge_rays`` the renderer's own edge rays (None: on at ``supersample`` 1, else
    ``cfg.train.stream_edge_rays``; without them a supersampled render is prefiltered,
    ``PREFILTER_SIGMA``; see the module docstring)."""
    seed = _check_int("seed", seed, 0)
    frame = _check_int("stream frame", frame, 0)
    supersample = default_supersample(cfg) if supersample is None else _check_int("supersample", supersample, 1)
    if edge_rays is None:
        edge_rays = supersample == 1 or bool(cfg.train.stream_edge_rays)
    rows, cols = (V.SENSOR_ROWS, V.SENSOR_COLS) if sensor is None else (_check_int("sensor rows", sensor[0], 2),
                                                                        _check_int("sensor cols", sensor[1], 8))
    tm = {}
    t0 = time.perf_counter()
    seq, cam = frame_camera(frame)
    index = STREAM_INDEX_OFFSET + frame
    rng = frame_rng(seed, index)
    scene = generate_scene(rng)
    tm["scene"] = time.perf_counter() - t0
    # ---- camera, at the network input x supersample
    t0 = time.perf_counter()
    P2r, Wr, Hr = render_projection(cam.P2, cfg, supersample)
    rcam = Camera(cam.name, (cam.P[0], cam.P[1], P2r, cam.P[3]), cam.Tr, (Wr, Hr))
    c = F.render_camera(scene, rcam, rng, edge_rays=edge_rays)                     # (Hr, Wr) images
    H_in, W_in = cfg.image.input_hw
    if supersample > 1:
        import cv2

        image = c["image"]
        if not edge_rays:                                                           # (Hr, Wr, 3) prefiltered
            image = cv2.GaussianBlur(image, (0, 0), PREFILTER_SIGMA, borderType=cv2.BORDER_REFLECT_101)
        image = cv2.resize(image, (W_in, H_in), interpolation=cv2.INTER_AREA)     # (H_in, W_in, 3) box mean
    else:
        image = c["image"]
    depth_q = (np.round(c["depth"].astype(np.float64) * 256.0) / 256.0).astype(np.float32)   # the PNG's 1/256 m
    depth = D.min_pool_depth(depth_q, (H_in, W_in))                              # (H_in, W_in)
    tm["camera"] = time.perf_counter() - t0
    out = dict(image=image, depth=depth, sequence=seq, camera=cam, index=index, frame=frame)
    # ---- target: voxelise at 0.2 m, visibility on the output grid, downsample once
    if targets:
        t0 = time.perf_counter()
        labels_full = F.voxel_labels(scene)                                       # (256, 256, 32)
        scale = cfg.grid.scale
        tm["voxelise"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        scan = F.scan_lidar(scene, rng)
        kw = dict(dims=cfg.grid.dims, size=cfg.grid.voxel_size, sensor_rows=rows, sensor_cols=cols)
        if scale == 1:                               # the output grid is the 0.2 m grid: the on-disk rule
            observed = F.drive_visibility(scene, labels_full, c["depth"], rcam, c["hits"], scan, **kw)["observed"]
        else:
            # lines of sight on the output grid, given an empty label grid (nothing excluded, no
            # foliage); never-observed voxels and foliage at 0.2 m, as on disk
            empty = np.zeros(cfg.grid.dims, np.uint8)
            vis = F.drive_visibility(scene, empty, c["depth"], rcam, c["hits"], scan, **kw)
            observed = _upsample(vis["observed"], scale) & ~V.never_observed(labels_full)   # (256, 256, 32)
            observed = penetrate_foliage_at(observed, np.flatnonzero(labels_full.reshape(-1) == VEGETATION),
                                            F.FOLIAGE_DEPTH_VOXELS)
        tm["visibility"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        labels_full[~observed] = 255                                              # as load_target does
        out["labels"] = fast_downsample_labels(labels_full, scale)                # (X, Y, Z)
        tm["downsample"] = time.perf_counter() - t0
    # ---- boxes: the label_2 objects, read back as the dataset reads them
    t0 = time.perf_counter()
    min_vis = max(1, math.ceil(MIN_VISIBLE_FULL_PX * Wr * Hr / (cfg.image.crop_w * cfg.image.crop_h)))
    kitti, _, _ = F._kitti_objects(scene, rcam, c["pid"], c["sil"], min_visible=min_vis)
    boxes, box_labels = ko.objects_to_lidar_boxes(kitti, cam.Tr, classes=tuple(cfg.det.classes))
    out["boxes"], out["box_labels"] = D.boxes_in_volume(boxes, box_labels)
    tm["boxes"] = time.perf_counter() - t0
    out["timings"] = tm
    return out


def _upsample(mask: np.ndarray, scale: int) -> np.ndarray:
    """(X, Y, Z) -> (sX, sY, sZ): every voxel becomes its scale^3 block."""
    for axis in range(3):
        mask = np.repeat(mask, scale, axis=axis)
    return mask


# --------------------------------------------------------------------------- the stream
class SyntheticStream(torch.utils.data.IterableDataset):
    """Frames 0, 1, 2, ... of synthetic stream ``seed`` as ``SemanticKITTIDataset`` items.

    ``stream[i]`` (or ``item(i)``) is frame i: always the same scene for the same (seed, i),
    on any machine, in any worker (``frame_rng``).  Training reads it through
    ``step_batches`` (``training.batches`` does), which fixes which frames make the batch of a
    (stage, step, rank), so a resumed run sees the frames the uninterrupted one would:

    * default: every item is a new scene.  Item k of stage s is frame
      ``start + (s - 1) * STAGE_FRAMES + k``: a run never sees a scene twice, stages and ranks
      included.
    * ``reuse=r`` (asked for when frames cost more than a training step): items come in blocks
      of ``block * r``; block b uses the ``block`` new frames ``b * block ..`` of the stage r
      times each, in a seeded shuffle; a process generates each frame once and keeps the
      current block's items (a ring of ``block`` items; with W DataLoader workers each keeps
      its own, so a frame may be made up to W times).
    * ``pool=N``: the N scenes ``start .. start + N - 1`` in every stage, in a new order every
      epoch (an on-disk set of N frames, without the disk; ``cache=N`` keeps them all).

    ``targets=False`` leaves out ``target`` (and the voxelisation and visibility it costs), as
    ``KittiObjectDataset`` items have none: for the detection stage.  ``len()`` is a nominal
    epoch (``epoch_frames``, default SemanticKITTI's 3834 labelled train frames, or N), used
    only where a step budget is counted in epochs (``training.default_steps``).
    Plain iteration (``for item in stream``) yields the items of stage 1 in order; inside
    DataLoader workers, worker w of W yields items w, w + W, ... (use ``step_batches`` for
    batches that do not depend on the worker count).
    """

    def __init__(self, cfg: Config, seed: int = 0, *, start: int = 0, pool: int | None = None, reuse: int = 1,
                 block: int = 16, cache: int | None = None, targets: bool = True, supersample: int | None = None,
                 epoch_frames: int = SEMANTIC_KITTI_TRAIN_FRAMES, sensor: tuple[int, int] | None = None):
        super().__init__()
        self.cfg = cfg
        self.seed = _check_int("seed", seed, 0)
        self.start = _check_int("start", start, 0)
        self.pool = None if pool is None else _check_int("pool", pool, 1)
        self.reuse = _check_int("reuse", reuse, 1)
        self.block = _check_int("block", block, 1)
        if self.pool is not None and self.reuse > 1:
            raise ValueError("pool=N already repeats its scenes every epoch; give pool or reuse, not both")
        self.cache = (self.block if self.reuse > 1 else 0) if cache is None else _check_int("cache", cache, 0)
        self.targets = bool(targets)
        self.supersample = default_supersample(cfg) if supersample is None else _check_int("supersample", supersample, 1)
        self.epoch_frames = _check_int("epoch_frames", epoch_frames, 1)
        self.sensor = None if sensor is None else (_check_int("sensor rows", sensor[0], 2),
                                                   _check_int("sensor cols", sensor[1], 8))
        for d, full in zip(cfg.grid.dims, FULL_DIMS):
            if d * cfg.grid.scale != full:
                raise ValueError(f"grid.scale={cfg.grid.scale} does not divide the 256x256x32 grid")
        self._items: OrderedDict[int, dict] = OrderedDict()      # the last ``cache`` items made here
        self.made = 0                                            # frames generated by this process

    def __len__(self) -> int:
        return self.pool if self.pool is not None else self.epoch_frames

    def __repr__(self) -> str:
        kind = (f"pool of {self.pool} scenes" if self.pool is not None else
                f"each scene {self.reuse} times in blocks of {self.block}" if self.reuse > 1 else "unique scenes")
        return (f"SyntheticStream(seed={self.seed}, start={self.start}, {kind}, targets={self.targets}, "
                f"supersample={self.supersample}, input {self.cfg.image.input_hw}, grid {self.cfg.grid.dims})")

    # ---- which frame
    def _perm(self, n: int, *key: int) -> np.ndarray:
        return np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, *key]))).permutation(n)

    def frame_of(self, k: int, stage: int = 1) -> int:
        """Frame of item k (k >= 0) of a stage's item sequence (see the class docstring)."""
        k = _check_int("item", k, 0)
        stage = _check_int("stage", stage, 1)
        if self.pool is not None:
            epoch, within = divmod(k, self.pool)
            return self.start + int(self._perm(self.pool, stage, epoch)[within])
        if self.reuse == 1:
            j = k
        else:
            b, slot = divmod(k, self.block * self.reuse)
            j = b * self.block + int(self._perm(self.block * self.reuse, stage, b)[slot]) // self.reuse
        if j >= STAGE_FRAMES:
            raise ValueError(f"item {k} is past the {STAGE_FRAMES} frames a stage of a stream holds")
        return self.start + (stage - 1) * STAGE_FRAMES + j

    # ---- one item
    def item(self, frame: int) -> dict:
        """Frame ``frame`` as a batch item: the keys, shapes and dtypes of ``SemanticKITTIDataset``
        (docs/interfaces.md, "The batch"); meta: root ``synthetic-stream:seed=S``, the sequence
        whose camera rendered it, frame = the 6+ digit stream frame, depth_source ``render``.
        Kept in this process's ring of the last ``cache`` items (``collate`` copies them)."""
        if frame in self._items:
            self._items.move_to_end(frame)
            return self._items[frame]
        it = self._make(frame)
        if self.cache:
            self._items[frame] = it
            while len(self._items) > self.cache:
                self._items.popitem(last=False)
        return it

    def _make(self, frame: int) -> dict:
        self.made += 1
        f = render_item(self.cfg, self.seed, frame, supersample=self.supersample, targets=self.targets,
                        sensor=self.sensor)
        cam = f["camera"]
        K, T = np.asarray(cam.P2)[:3, :3].copy(), np.asarray(cam.Tr).copy()   # as semantic_kitti.cam_params
        depth = f["depth"]
        it = {"img": D.normalise_image(f["image"], self.cfg), **D.cached_projection(K, T, self.cfg),
              "depth": torch.from_numpy(depth), "has_depth": torch.tensor(bool((depth > 0).any())),
              "K": torch.from_numpy(K.astype(np.float32)), "T_velo_2_cam": torch.from_numpy(T.astype(np.float32))}
        if self.targets:
            it["target"] = torch.from_numpy(f["labels"].astype(np.int64))          # (X, Y, Z)
        it["boxes"] = torch.from_numpy(np.ascontiguousarray(f["boxes"], np.float32))
        it["box_labels"] = torch.from_numpy(np.ascontiguousarray(f["box_labels"], np.int64))
        it["meta"] = {"root": f"synthetic-stream:seed={self.seed}", "sequence": f["sequence"],
                      "frame": f"{frame:06d}", "image_size": tuple(cam.size), "depth_source": "render"}
        return it

    def __getitem__(self, frame: int) -> dict:
        return self.item(frame)

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        w, n = (info.id, info.num_workers) if info is not None else (0, 1)
        k = w
        while True:
            yield self.item(self.frame_of(k))
            k += n

    # ---- batches for training
    def step_batches(self, batch_size: int, collate, *, stage: int = 1, start_step: int = 0, rank: int = 0,
                     world: int = 1) -> "StepBatches":
        """An IterableDataset of (step, batch) from ``start_step`` on: the batch of a step holds
        items ``(step * world + rank) * batch_size + j``, j < batch_size (``frame_of``), whatever
        the number of DataLoader workers (worker w makes the batches of steps w, w + W, ...)."""
        return StepBatches(self, batch_size, collate, stage=stage, start_step=start_step, rank=rank, world=world)


class StepBatches(torch.utils.data.IterableDataset):
    """(step, collated batch) of a ``SyntheticStream``, forever; see ``SyntheticStream.step_batches``.
    Load it with ``DataLoader(..., batch_size=None)``: each worker builds whole batches."""

    def __init__(self, stream: SyntheticStream, batch_size: int, collate, *, stage: int, start_step: int,
                 rank: int, world: int):
        super().__init__()
        self.stream, self.collate = stream, collate
        self.batch_size = _check_int("batch_size", batch_size, 1)
        self.stage = _check_int("stage", stage, 1)
        self.start_step = _check_int("start_step", start_step, 0)
        self.world = _check_int("world", world, 1)
        self.rank = _check_int("rank", rank, 0)
        if self.rank >= self.world:
            raise ValueError(f"rank {rank} must be below world {world}")

    def items_of(self, step: int) -> list[int]:
        """The item numbers (``frame_of``'s k) of a step's batch."""
        first = (step * self.world + self.rank) * self.batch_size
        return list(range(first, first + self.batch_size))

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        w, n = (info.id, info.num_workers) if info is not None else (0, 1)
        step = self.start_step + w
        while True:
            frames = [self.stream.frame_of(k, self.stage) for k in self.items_of(step)]
            yield step, self.collate([self.stream.item(f) for f in frames])
            step += n


def streaming_datasets(cfg: Config, seed: int | None = None, *, pool: int | None = None, reuse: int = 1,
                       det_reuse: int | None = None,
                       supersample: int | None = None) -> tuple[SyntheticStream, SyntheticStream]:
    """(SSC training stream, detection training stream) of stream ``seed`` (None: cfg.train.seed)
    for ``training.train(ssc_dataset=..., det_dataset=...)``: a new scene at every item by
    default; ``reuse=r`` uses each scene r times, ``pool=N`` the same N scenes (``SyntheticStream``);
    ``det_reuse`` (None: ``reuse``) is the detection stream's own r.
    The detection stream skips the targets.  Validation stays on a written data set
    (``make-data``'s val frames, whose RNG indices the stream never uses)."""
    seed = cfg.train.seed if seed is None else seed
    kw = dict(pool=pool, supersample=supersample, cache=pool)
    det_reuse = reuse if det_reuse is None else det_reuse
    return (SyntheticStream(cfg, seed, reuse=reuse, **kw),
            SyntheticStream(cfg, seed, targets=False, reuse=det_reuse, **kw))
