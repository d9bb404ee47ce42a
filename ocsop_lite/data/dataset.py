"""Torch datasets over real (or synthetic) SemanticKITTI and KITTI-object roots, ``build_datasets`` and ``collate``.

Each item is a dict of tensors for the configured preset (``docs/interfaces.md``, "The batch"):

    img            (3, H, W) float32   top-left crop 1220x370, resized by cfg.image.resize, (x/255 - mean) / std
    target         (X, Y, Z) int64     learning ids on cfg.grid.dims, 255 = unknown/invalid (SemanticKITTI only)
    proj_uv        (N', 2)   float32   continuous (u, v) in the 1220x370 crop of each lifting-grid voxel centre
    proj_depth     (N',)     float32   camera z of each lifting-grid voxel centre, metres
    fov_mask       (N',)     bool      MonoScene's FoV rule on the lifting grid (N' = X'Y'Z', C order)
    fov_mask_out   (X, Y, Z) bool      the same rule on the output grid
    depth          (H, W)    float32   z-depth at the network input resolution, 0 = no value
    has_depth      ()        bool
    K              (3, 3)    float32   P2[:3, :3] of the full-resolution crop
    T_velo_2_cam   (4, 4)    float32   Tr (SemanticKITTI) or R0_rect @ Tr_velo_to_cam (KITTI object)
    ext_depth      (H, W)    float32   an external depth map for setting IV (only with ``ext_depth=FOLDER``)
    boxes          (n, 7)    float32   LiDAR [x, y, z, l, w, h, yaw], centre inside the volume (when the root has boxes)
    box_labels     (n,)      int64     index into cfg.det.classes
    meta           dict                root, sequence, frame, image_size (W, H), depth_source

The target follows MonoScene / the official evaluation: raw ``.label`` -> ``classes.to_learning``
(unlabelled raw ids -> 255) -> voxels set in ``.invalid`` -> 255 -> ``geometry.downsample_labels``
by cfg.grid.scale (MonoScene's majority rule). The projection uses ``geometry.vox2pix``
(MonoScene's K = P2[:3, :3], T = Tr, nearest pixel, z > 0) and is computed once per distinct
calibration (cached by its bytes), so ``__getitem__`` only reads files.

We chose (the paper and MonoScene are silent or differ):
  * Depth, in order of preference: ``depth/NNNNNN.png`` (this project's rendered z-depth),
    else the velodyne scan projected with the same K, T (nearest point per pixel), else zeros
    with ``has_depth = False``. It is resized to the network input by min-pooling the valid
    values of the source pixels that fall in each output pixel (every source pixel belongs
    to exactly one output pixel): the nearest surface wins, as in a z-buffer, and no
    interpolated depth between a foreground edge and the background is invented.
  * Frames: ``require_label="auto"`` keeps only frames with a voxel ``.label`` when any
    frame of the selected sequences has one (real SemanticKITTI labels every 5th frame),
    else every frame with an image (test sequences, prediction).
  * Boxes: the root "has boxes" when any selected sequence has ``label_2/``; then every item
    carries ``boxes`` (empty for a frame without a file). Boxes whose centre lies outside the
    51.2 m volume are dropped, the others are kept whole (not clipped).
  * Old-release grids (``../shared/kitti_samples``) are shifted by one voxel in z; pass
    ``zshift=True`` to undo it explicitly. Nothing is corrected silently.
  * Image resize: cv2.INTER_AREA (an anti-aliased downscale); identity at resize = 1.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .. import classes, geometry
from ..config import SCENE_SIZE, VOXEL_ORIGIN, Config
from ..errors import DataFormatError
from . import kitti_object as ko
from . import semantic_kitti as sk


# --------------------------------------------------------------------------- pieces (also used by `inspect`)
def load_cropped_image(path, cfg: Config) -> tuple[np.ndarray, tuple[int, int]]:
    """Image -> top-left crop uint8 (crop_h, crop_w, 3) and the original size (W, H)."""
    img = sk.read_image(path)                                       # (H, W, 3) RGB
    H, W = img.shape[:2]
    cw, ch = cfg.image.crop_w, cfg.image.crop_h
    if H < ch or W < cw:
        raise DataFormatError(path, f"image of {W}x{H} is smaller than the {cw}x{ch} top-left crop")
    return img[:ch, :cw], (W, H)


def normalise_image(crop: np.ndarray, cfg: Config) -> torch.Tensor:
    """uint8 crop (h, w, 3) -> float32 (3, H, W) at cfg.image.input_hw, ImageNet-normalised."""
    import cv2

    H, W = cfg.image.input_hw
    if crop.shape[:2] != (H, W):
        crop = cv2.resize(crop, (W, H), interpolation=cv2.INTER_AREA)   # (H, W, 3)
    x = crop.astype(np.float32) / 255.0
    x = (x - np.asarray(cfg.image.mean, np.float32)) / np.asarray(cfg.image.std, np.float32)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))   # (3, H, W)


def load_target(label_path, invalid_path, scale: int, zshift: bool = False) -> np.ndarray:
    """Raw ``.label`` (+ optional ``.invalid``) -> learning ids uint8 on the grid 256/scale."""
    learn = classes.to_learning(sk.read_label(label_path, zshift=zshift))     # (256, 256, 32) uint8
    if invalid_path is not None and Path(invalid_path).exists():
        learn[sk.read_bits(invalid_path, zshift=zshift)] = classes.IGNORE
    return geometry.downsample_labels(learn, scale)                          # (X, Y, Z)


def projection(K: np.ndarray, T: np.ndarray, cfg: Config) -> dict[str, torch.Tensor]:
    """Lifting-grid projection and the output-grid FoV mask for one calibration."""
    g, im = cfg.grid, cfg.image
    uv, _pix, depth, fov = geometry.vox2pix(T, K, g.lift_dims, g.lift_voxel_size, g.origin, im.crop_w, im.crop_h)
    fov_out = geometry.fov_mask(T, K, g.dims, g.voxel_size, g.origin, im.crop_w, im.crop_h)
    return {"proj_uv": torch.from_numpy(uv.astype(np.float32)),             # (N', 2)
            "proj_depth": torch.from_numpy(depth.astype(np.float32)),       # (N',)
            "fov_mask": torch.from_numpy(fov),                               # (N',)
            "fov_mask_out": torch.from_numpy(fov_out)}                       # (X, Y, Z)


_PROJECTIONS: dict[tuple, dict[str, torch.Tensor]] = {}


def cached_projection(K: np.ndarray, T: np.ndarray, cfg: Config) -> dict[str, torch.Tensor]:
    """``projection`` computed once per calibration and process: a data set has a few
    calibrations (the flip augmentation adds their mirrors, the stream its cameras). The
    tensors are shared between items; ``collate`` stacks copies."""
    K = np.ascontiguousarray(K, np.float64)
    T = np.ascontiguousarray(T, np.float64)
    key = (K.tobytes(), T.tobytes(), cfg.grid, cfg.image)
    if key not in _PROJECTIONS:
        if len(_PROJECTIONS) >= 64:
            _PROJECTIONS.clear()
        _PROJECTIONS[key] = projection(K, T, cfg)
    return _PROJECTIONS[key]


def scan_depth(points: np.ndarray, K: np.ndarray, T: np.ndarray, width: int, height: int) -> np.ndarray:
    """Velodyne points (N, 3+) -> sparse z-depth (height, width) float32: the nearest point per pixel."""
    uv, z = geometry.project_points(points[:, :3], T, K)
    pix = np.round(uv).astype(np.int64)
    ok = (z > 0) & (pix[:, 0] >= 0) & (pix[:, 0] < width) & (pix[:, 1] >= 0) & (pix[:, 1] < height)
    flat = pix[ok, 1] * width + pix[ok, 0]
    d = np.full(width * height, np.inf)
    np.minimum.at(d, flat, z[ok])
    d[~np.isfinite(d)] = 0.0
    return d.reshape(height, width).astype(np.float32)


def min_pool_depth(depth: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """(H, W) depth, 0 = none -> (h, w): min of the valid source pixels falling in each output pixel.

    Source row r belongs to output row floor(r * h / H) (same for columns), so any ratio works.
    """
    H, W = depth.shape
    h, w = out_hw
    if (H, W) == (h, w):
        return depth.astype(np.float32, copy=True)
    rows = (np.arange(H) * h) // H                                   # (H,) output row of each source row
    cols = (np.arange(W) * w) // W                                   # (W,)
    idx = (rows[:, None] * w + cols[None, :]).reshape(-1)           # (H*W,) output pixel of each source pixel
    vals = np.where(depth > 0, depth, np.inf).reshape(-1).astype(np.float64)
    out = np.full(h * w, np.inf)
    np.minimum.at(out, idx, vals)
    out[~np.isfinite(out)] = 0.0
    return out.reshape(h, w).astype(np.float32)


def boxes_in_volume(boxes: np.ndarray, labels: np.ndarray):
    """Keep boxes whose centre lies in the 51.2 m x 51.2 m x 6.4 m volume."""
    lo = np.asarray(VOXEL_ORIGIN)
    hi = lo + np.asarray(SCENE_SIZE)
    keep = np.all((boxes[:, :3] >= lo) & (boxes[:, :3] < hi), axis=1)
    return boxes[keep], labels[keep]


class _Base(torch.utils.data.Dataset):
    """Shared per-frame assembly: image, projection (cached per calib), depth, boxes."""

    def __init__(self, cfg: Config):
        self.cfg = cfg

    def _projection(self, K: np.ndarray, T: np.ndarray) -> dict[str, torch.Tensor]:
        return cached_projection(K, T, self.cfg)

    def _common(self, image_path, K, T, depth_path, velo_path):
        crop, size = load_cropped_image(image_path, self.cfg)
        hw = self.cfg.image.input_hw
        if depth_path is not None and Path(depth_path).exists():
            full, source = self._cropped_depth(depth_path), "png"
        elif velo_path is not None and Path(velo_path).exists():
            full = scan_depth(sk.read_velodyne(velo_path), K, T, self.cfg.image.crop_w, self.cfg.image.crop_h)
            source = "velodyne"
        else:
            full, source = None, "none"
        depth = np.zeros(hw, np.float32) if full is None else min_pool_depth(full, hw)
        item = {"img": normalise_image(crop, self.cfg), **self._projection(K, T),
                "depth": torch.from_numpy(depth), "has_depth": torch.tensor(bool((depth > 0).any())),
                "K": torch.from_numpy(np.asarray(K, np.float32)),
                "T_velo_2_cam": torch.from_numpy(np.asarray(T, np.float32))}
        return item, size, source

    def _cropped_depth(self, path) -> np.ndarray:
        """A KITTI depth PNG, cropped top-left like the image: (crop_h, crop_w) metres, 0 = none."""
        full = sk.read_depth(path)
        ch, cw = self.cfg.image.crop_h, self.cfg.image.crop_w
        if full.shape[0] < ch or full.shape[1] < cw:
            raise DataFormatError(path, f"depth map of {full.shape[1]}x{full.shape[0]} is smaller "
                                        f"than the {cw}x{ch} crop")
        return full[:ch, :cw]

    def _boxes(self, label_2_path, T_velo_to_rect):
        if label_2_path is None or not Path(label_2_path).exists():
            boxes, labels = np.zeros((0, 7), np.float32), np.zeros((0,), np.int64)
        else:
            boxes, labels = ko.objects_to_lidar_boxes(ko.read_label_2(label_2_path), T_velo_to_rect,
                                                      classes=tuple(self.cfg.det.classes))
            boxes, labels = boxes_in_volume(boxes, labels)
        return torch.from_numpy(boxes), torch.from_numpy(labels)


# --------------------------------------------------------------------------- SemanticKITTI
class SemanticKITTIDataset(_Base):
    """Frames of a SemanticKITTI-layout root (real or synthetic).

    split: ``"train"`` / ``"val"`` / ``"test"`` (SemanticKITTI's sequences, those present) or a
    list of sequence names. ``cache=True`` keeps the downsampled targets in memory (a 4 MiB
    ``.label`` read + downsample per step would dominate a lite training step).
    """

    def __init__(self, root, cfg: Config, split="train", *, require_label="auto", cache: bool = False,
                 zshift: bool = False, frames: list[tuple[str, str]] | None = None, ext_depth: str | None = None):
        super().__init__(cfg)
        self.ext_depth = ext_depth      # folder name under sequences/SS/ holding external depth PNGs (setting IV)
        self.root = Path(root)
        self.zshift, self.cache = zshift, cache
        self.sequences = sk.resolve_sequences(self.root, split)
        if frames is None:
            frames = sk.list_frames(self.root, self.sequences)
            labelled = [f for f in frames if sk.frame_paths(self.root, *f)["label"].exists()]
            if require_label is True or (require_label == "auto" and labelled):
                frames = labelled
        self.frames = list(frames)
        if not self.frames:
            raise DataFormatError(self.root, f"no frames with an image{' and a voxel .label' if require_label is True else ''} "
                                             f"in sequences {self.sequences} (expected sequences/SS/image_2/NNNNNN.png)")
        self.calibs = {s: sk.read_calib(sk.sequence_dir(self.root, s) / "calib.txt")
                       for s in sorted({s for s, _ in self.frames})}
        self.has_boxes = any((sk.sequence_dir(self.root, s) / "label_2").is_dir() for s in self.calibs)
        self._targets: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.frames)

    def target(self, i: int) -> np.ndarray | None:
        if i in self._targets:
            return self._targets[i]
        p = sk.frame_paths(self.root, *self.frames[i])
        if not p["label"].exists():
            return None
        t = load_target(p["label"], p["invalid"], self.cfg.grid.scale, zshift=self.zshift)
        if self.cache:
            self._targets[i] = t
        return t

    def __getitem__(self, i: int) -> dict:
        seq, frame = self.frames[i]
        p = sk.frame_paths(self.root, seq, frame)
        K, T = sk.cam_params(self.calibs[seq])
        item, size, source = self._common(p["image"], K, T, p["depth"], p["velodyne"])
        t = self.target(i)
        if t is not None:
            item["target"] = torch.from_numpy(t.astype(np.int64))             # (X, Y, Z)
        if self.ext_depth is not None:
            # setting IV on real data: any depth map the user provides, as KITTI depth PNGs in
            # sequences/SS/<ext_depth>/NNNNNN.png (uint16 = metres * 256, 0 = none)
            path = sk.sequence_dir(self.root, seq) / self.ext_depth / f"{frame}.png"
            if not path.exists():
                raise DataFormatError(path, "external depth map not found (expected a KITTI depth PNG, "
                                            "uint16 = metres * 256)")
            item["ext_depth"] = torch.from_numpy(min_pool_depth(self._cropped_depth(path), self.cfg.image.input_hw))
        if self.has_boxes:
            item["boxes"], item["box_labels"] = self._boxes(p["label_2"], T)   # R0_rect = I
        item["meta"] = {"root": str(self.root), "sequence": seq, "frame": frame, "image_size": size,
                        "depth_source": source}
        return item


# --------------------------------------------------------------------------- KITTI object
class KittiObjectDataset(_Base):
    """Frames of a KITTI 3D-object root: ``split`` names ``ImageSets/<split>.txt`` (None: all images).

    No ``target`` (KITTI object has no voxel labels); boxes from ``label_2`` when present.
    """

    def __init__(self, root, cfg: Config, split: str | None = "train", *, frames: list[str] | None = None):
        super().__init__(cfg)
        self.root = Path(root)
        self.frames = list(frames) if frames is not None else ko.list_object_frames(self.root, split)
        if not self.frames:
            raise DataFormatError(self.root, f"no frames with an image in split {split!r}")
        self.has_boxes = (self.root / "training" / "label_2").is_dir()

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        frame = self.frames[i]
        p = ko.object_paths(self.root, frame)
        calib = ko.read_object_calib(p["calib"])
        K, T = calib["P2"][:3, :3].copy(), ko.velo_to_rect(calib)
        item, size, source = self._common(p["image"], K, T, None, p["velodyne"])
        if self.has_boxes:
            item["boxes"], item["box_labels"] = self._boxes(p["label_2"], T)
        item["meta"] = {"root": str(self.root), "sequence": None, "frame": frame, "image_size": size,
                        "depth_source": source}
        return item


# --------------------------------------------------------------------------- collate
LIST_KEYS = ("boxes", "box_labels", "meta")


def build_datasets(cfg: Config, ssc_root, det_root, split="train", ext_depth=None):
    """(SSC data set or None, detection data set or None) for a split (roots from ``roots.resolve_roots``).

    Without a KITTI-object root, the detection data set is the SSC one when its frames carry
    ``label_2/`` boxes."""
    ssc = (SemanticKITTIDataset(ssc_root, cfg, split=split, cache=True, ext_depth=ext_depth)
           if ssc_root is not None else None)
    if det_root is not None:
        det = KittiObjectDataset(det_root, cfg, split=split)
    elif ssc is not None and ssc.has_boxes:
        det = ssc
    else:
        det = None
    return ssc, det


def collate(items: list[dict]) -> dict:
    """Stack tensors along a new batch dim; ``boxes``, ``box_labels``, ``meta`` stay lists."""
    if not items:
        raise ValueError("collate: empty batch")
    keys = set(items[0])
    for n, it in enumerate(items[1:], 1):
        if set(it) != keys:
            raise ValueError(f"collate: item {n} has keys {sorted(it)}, item 0 has {sorted(keys)}")
    out = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        out[k] = vals if k in LIST_KEYS else torch.stack(vals)      # (B, ...)
    return out
