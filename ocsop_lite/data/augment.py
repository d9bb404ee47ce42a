"""Training augmentation that keeps image, voxels and boxes consistent: the horizontal flip.

The paper says nothing about augmentation. We chose MonoScene's (its SemanticKITTI training
flips the image left-right with probability 0.5 and mirrors the voxel labels along Y), because
it doubles the distinct scenes the detector sees at no cost and it is exact:

* the volume is symmetric about the camera's vertical plane y = 0 (y in [-25.6, 25.6] m), so
  voxel index j along Y mirrors to Y - 1 - j (centre y -> -y) with no resampling;
* the mirrored world is seen by a mirrored camera. With F = diag(1, -1, 1) (velodyne y -> -y)
  and M = diag(-1, 1, 1) (camera x -> -x), the flipped frame's calibration is
  T' = [M R F | M t] and K' = K with cx' = (W - 1) - cx (pixel centres at integers, W the
  crop width). Then a mirrored point F p projects to u' = (W - 1) - u, v' = v: exactly the
  flipped image's pixel of the original point. det(M R F) = det(R), so T' is a rigid motion;
* LiDAR boxes (x, y, z, l, w, h, yaw) mirror to (x, -y, z, l, w, h, -yaw).

The projection of the flipped frame (``proj_uv``, ``proj_depth``, ``fov_mask``,
``fov_mask_out``) is recomputed from (K', T') with ``dataset.cached_projection``, the function that made
the original's, so everything downstream (lifting, pseudo-LiDAR of setting IV, depth
supervision, the fusion's box projection) sees one consistent frame; tests/test_augment.py
checks the projections, the lifted features and the box corners against the mirrored originals.

Flipping the network's input image (and depth map) instead of the crop is exact when the crop
width is a multiple of the input width (lite: 1220 = 4 x 305; full: resize 1); otherwise the
resize is only approximately symmetric and ``flip_item`` says so.
"""
from __future__ import annotations

import numpy as np
import torch

from ..config import Config
from .dataset import cached_projection

# item keys and how the flip treats them
_IMAGE_KEYS = ("img", "depth", "ext_depth")               # (..., H, W): reverse W
_VOXEL_KEYS = ("target",)                                  # (X, Y, Z): reverse Y
_PROJECTION_KEYS = ("proj_uv", "proj_depth", "fov_mask", "fov_mask_out")   # recomputed
_KEPT_KEYS = ("has_depth", "box_labels")
_KNOWN = set(_IMAGE_KEYS + _VOXEL_KEYS + _PROJECTION_KEYS + _KEPT_KEYS + ("K", "T_velo_2_cam", "boxes", "meta"))

_F = np.diag([1.0, -1.0, 1.0])        # velodyne frame: y -> -y
_M = np.diag([-1.0, 1.0, 1.0])        # camera frame: x -> -x


def flip_calibration(K: np.ndarray, T: np.ndarray, crop_w: int) -> tuple[np.ndarray, np.ndarray]:
    """(K (3, 3), T_velo_2_cam (4, 4)) of the mirrored frame (module docstring): a mirrored point
    projects to u' = (crop_w - 1) - u, v' = v."""
    K = np.asarray(K, np.float64)
    T = np.asarray(T, np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"flip_calibration: expected K (3, 3) and T (4, 4), got {K.shape} and {T.shape}")
    K2 = K.copy()
    K2[0, 2] = (crop_w - 1) - K[0, 2]
    K2[0, 1] = -K[0, 1]                                   # skew (0 for KITTI) changes sign with x
    T2 = T.copy()
    T2[:3, :3] = _M @ T[:3, :3] @ _F
    T2[:3, 3] = _M @ T[:3, 3]
    return K2, T2


def flip_boxes(boxes: torch.Tensor) -> torch.Tensor:
    """(N, 7) LiDAR boxes (x, y, z, l, w, h, yaw) mirrored about y = 0: y -> -y, yaw -> -yaw."""
    if boxes.ndim != 2 or boxes.shape[-1] != 7:
        raise ValueError(f"flip_boxes: boxes must be (N, 7), got {tuple(boxes.shape)}")
    out = boxes.clone()
    out[:, 1] = -boxes[:, 1]
    out[:, 6] = -boxes[:, 6]
    return out


def flip_item(item: dict, cfg: Config) -> dict:
    """One frame (a data set item, unbatched) mirrored left-right; a new dict, the input untouched.
    Flipping twice gives the original back (tensors bit-exact, K and T to rounding)."""
    unknown = set(item) - _KNOWN
    if unknown:
        raise KeyError(f"flip_item: item keys {sorted(unknown)} have no flip rule (augment.py)")
    crop_w = cfg.image.crop_w
    h, w = cfg.image.input_hw
    img = item["img"]
    if img.shape[-1] != w:
        raise ValueError(f"flip_item: img width {img.shape[-1]} is not the config's input width {w}")
    K = item["K"].detach().cpu().double().numpy()
    T = item["T_velo_2_cam"].detach().cpu().double().numpy()
    K2, T2 = flip_calibration(K, T, crop_w)
    out = {}
    for k in _IMAGE_KEYS:
        if k in item:
            out[k] = torch.flip(item[k], dims=(-1,))                               # (..., H, W)
    for k in _VOXEL_KEYS:
        if k in item:
            out[k] = torch.flip(item[k], dims=(-2,))                               # (X, Y, Z): Y reversed
    out.update({k: v for k, v in cached_projection(K2, T2, cfg).items() if k in item})
    for k in _KEPT_KEYS:
        if k in item:
            out[k] = item[k]
    out["K"] = torch.from_numpy(K2.astype(np.float32))
    out["T_velo_2_cam"] = torch.from_numpy(T2.astype(np.float32))
    if "boxes" in item:
        out["boxes"] = flip_boxes(item["boxes"])
    if "meta" in item:
        out["meta"] = {**item["meta"], "flipped": not item["meta"].get("flipped", False)}
    return out


def flip_batch(batch: dict, flips, cfg: Config) -> dict:
    """A collated batch with the frames ``b`` where ``flips[b]`` is true mirrored (``flip_item``)."""
    n = batch["img"].shape[0]
    flips = [bool(f) for f in flips]
    if len(flips) != n:
        raise ValueError(f"flip_batch: {len(flips)} flip flags for a batch of {n}")
    if not any(flips):
        return batch
    list_keys = ("boxes", "box_labels", "meta")
    items = [{k: v[b] for k, v in batch.items()} for b in range(n)]       # unbatched frames
    items = [flip_item(it, cfg) if f else it for it, f in zip(items, flips)]
    out = {}
    for k in batch:
        vals = [it[k] for it in items]
        out[k] = vals if k in list_keys else torch.stack(vals)                     # (B, ...)
    return out


def augment_batch(batch: dict, cfg: Config, rng: np.random.Generator) -> dict:
    """Training augmentation of a collated batch: each frame flipped with probability
    ``cfg.train.flip`` (one draw of ``rng`` per frame, so a seeded rng gives a reproducible run)."""
    p = float(cfg.train.flip)
    n = batch["img"].shape[0]
    draws = rng.random(n)                                                          # always drawn: same stream for any p
    if p <= 0.0:
        return batch
    return flip_batch(batch, draws < p, cfg)


__all__ = ["flip_calibration", "flip_boxes", "flip_item", "flip_batch", "augment_batch"]
