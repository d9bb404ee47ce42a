"""Geometry: voxel grids, camera projection, FoV masks, 3D box frames, label downsampling.

Frames (SemanticKITTI / KITTI):
  * LiDAR (velodyne): x forward, y left, z up, metres. The SSC volume lives here.
  * Rectified camera (KITTI "rect", cam-0 rectified): x right, y down, z forward.
    p_rect = R0_rect @ Tr_velo_to_cam @ [p_velo; 1]. In the odometry calib.txt (what
    SemanticKITTI ships) ``Tr`` already maps velodyne to rectified cam-0, so R0 = I there.
  * Pixels of cam-2: MonoScene's convention, which this project follows exactly:
    K = P2[:3, :3], T = Tr (4x4), p_cam = T @ [p; 1], (u, v) = (K p_cam)[:2] / z.
    The 6 cm baseline in P2[:, 3] is ignored, as in MonoScene; the nearest pixel is
    round(u), round(v) (numpy/torch round half to even), and a point is in the field of
    view when 0 <= u < W, 0 <= v < H (on the rounded pixel) and z > 0, with W x H the
    top-left crop 1220 x 370.

Boxes in the LiDAR frame are (N, 7) = [x, y, z, l, w, h, yaw]: geometric centre, length
along the heading, width, height, heading angle around +z from +x (counter-clockwise).
KITTI ``label_2`` boxes are (h, w, l), bottom-centre location in the rect frame and
rotation_y around the camera's +y (down) axis; conversion follows KITTI's devkit:
yaw = -rotation_y - pi/2, wrapped to [-pi, pi) (the small tilt between the frames is
ignored for the angle, as OpenPCDet does; centres use the full transform).

Label downsampling follows MonoScene's ``_downsample_label``: in each block of s^3
voxels, if more than 95 % are empty (0) or unknown (255) the coarse voxel is empty or
unknown, whichever is more frequent (ties -> unknown); otherwise it is the most frequent
semantic label (ties -> the smaller id, as ``np.argmax(np.bincount(...))``).
"""
from __future__ import annotations

import math

import numpy as np

from .config import CROP_H, CROP_W, FULL_DIMS, FULL_VOXEL_SIZE, VOXEL_ORIGIN


# --------------------------------------------------------------------------- voxels
def voxel_centres(dims=FULL_DIMS, voxel_size=FULL_VOXEL_SIZE, origin=VOXEL_ORIGIN) -> np.ndarray:
    """Centres of all voxels, (X, Y, Z, 3) float64, LiDAR frame: origin + (idx + 0.5) * size."""
    axes = [origin[i] + (np.arange(dims[i], dtype=np.float64) + 0.5) * voxel_size for i in range(3)]
    gx, gy, gz = np.meshgrid(*axes, indexing="ij")           # each (X, Y, Z)
    return np.stack([gx, gy, gz], axis=-1)                    # (X, Y, Z, 3)


def points_to_voxel_index(points: np.ndarray, dims=FULL_DIMS, voxel_size=FULL_VOXEL_SIZE,
                          origin=VOXEL_ORIGIN):
    """Integer voxel index (N, 3) of points (N, 3) and a mask of those inside the grid."""
    idx = np.floor((np.asarray(points, dtype=np.float64) - np.asarray(origin)) / voxel_size).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.asarray(dims)), axis=1)
    return idx, inside


# --------------------------------------------------------------------------- camera
def as_homogeneous(T: np.ndarray) -> np.ndarray:
    """A 3x4 or 4x4 rigid transform as 4x4."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (4, 4):
        return T
    if T.shape == (3, 4):
        return np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    raise ValueError(f"transform must be 3x4 or 4x4, got {T.shape}")


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 3x4/4x4 transform to points (N, 3)."""
    T = as_homogeneous(T)
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def project_points(points: np.ndarray, T: np.ndarray, K: np.ndarray):
    """LiDAR points (N, 3) -> continuous pixels (N, 2) and camera depth z (N,).

    (u, v) = (K (T p))[:2] / z. Points with z <= 0 get non-finite-safe but meaningless
    pixels; use the depth to mask them.
    """
    cam = transform_points(T, points)                        # (N, 3) camera frame
    z = cam[:, 2]
    safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
    K = np.asarray(K, dtype=np.float64)
    u = K[0, 0] * cam[:, 0] / safe + K[0, 1] * cam[:, 1] / safe + K[0, 2]
    v = K[1, 1] * cam[:, 1] / safe + K[1, 2]
    return np.stack([u, v], axis=1), z


def vox2pix(T: np.ndarray, K: np.ndarray, dims=FULL_DIMS, voxel_size=FULL_VOXEL_SIZE,
            origin=VOXEL_ORIGIN, img_w: int = CROP_W, img_h: int = CROP_H):
    """MonoScene's ``vox2pix`` for every voxel centre, flattened in (X, Y, Z) C order.

    Returns ``uv`` (N, 2) float64 continuous pixels, ``pix`` (N, 2) int64 nearest pixels,
    ``depth`` (N,) camera z in metres, ``fov_mask`` (N,) bool; N = X * Y * Z.
    """
    centres = voxel_centres(dims, voxel_size, origin).reshape(-1, 3)   # (N, 3)
    uv, depth = project_points(centres, T, K)
    pix = np.round(uv).astype(np.int64)                                 # nearest pixel
    fov = ((pix[:, 0] >= 0) & (pix[:, 0] < img_w) & (pix[:, 1] >= 0) & (pix[:, 1] < img_h)
           & (depth > 0))
    return uv, pix, depth, fov


def fov_mask(T, K, dims=FULL_DIMS, voxel_size=FULL_VOXEL_SIZE, origin=VOXEL_ORIGIN,
             img_w: int = CROP_W, img_h: int = CROP_H) -> np.ndarray:
    """(X, Y, Z) bool: voxel centres that project into the cropped image with z > 0."""
    return vox2pix(T, K, dims, voxel_size, origin, img_w, img_h)[3].reshape(dims)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by (sx, sy) (pixel-centre convention, as cv2.resize)."""
    K = np.asarray(K, dtype=np.float64).copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 1] *= sy
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def crop_top_left(image: np.ndarray, width: int = CROP_W, height: int = CROP_H, name: str = "image") -> np.ndarray:
    """MonoScene's crop: image[:height, :width]. Real KITTI images come in several sizes."""
    if image.ndim < 2 or image.shape[0] < height or image.shape[1] < width:
        raise ValueError(f"{name}: image of {image.shape[1]}x{image.shape[0]} is smaller than the "
                         f"{width}x{height} crop")
    return image[:height, :width]


# --------------------------------------------------------------------------- boxes
def rect_from_velo(R0_rect: np.ndarray | None, Tr_velo_to_cam: np.ndarray) -> np.ndarray:
    """4x4 transform LiDAR -> rectified camera: R0_rect (3x3, identity if None) @ Tr."""
    R = np.eye(4)
    if R0_rect is not None:
        R[:3, :3] = np.asarray(R0_rect, dtype=np.float64).reshape(3, 3)
    return R @ as_homogeneous(Tr_velo_to_cam)


def camera_box_to_lidar(location, dims_hwl, rotation_y, velo_to_rect: np.ndarray) -> np.ndarray:
    """KITTI label box(es) -> LiDAR boxes (N, 7) [x, y, z, l, w, h, yaw].

    location: (N, 3) bottom centre in rect frame; dims_hwl: (N, 3) (h, w, l);
    rotation_y: (N,) around the camera's y axis. The centre is lifted by h/2 along the
    camera's -y (up) before transforming.
    """
    loc = np.atleast_2d(np.asarray(location, dtype=np.float64))
    hwl = np.atleast_2d(np.asarray(dims_hwl, dtype=np.float64))
    ry = np.atleast_1d(np.asarray(rotation_y, dtype=np.float64))
    centre_rect = loc - np.stack([np.zeros_like(ry), hwl[:, 0] / 2, np.zeros_like(ry)], axis=1)
    rect_to_velo = np.linalg.inv(as_homogeneous(velo_to_rect))
    centre = transform_points(rect_to_velo, centre_rect)
    # KITTI devkit / OpenPCDet convention: yaw = -ry - pi/2 (exact inverse below).
    yaw = wrap_angle(-ry - np.pi / 2)
    return np.concatenate([centre, hwl[:, [2, 1, 0]], yaw[:, None]], axis=1)


def lidar_box_to_camera(boxes: np.ndarray, velo_to_rect: np.ndarray):
    """LiDAR boxes (N, 7) -> (location (N, 3) bottom centre rect, dims_hwl (N, 3), rotation_y (N,))."""
    boxes = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
    T = as_homogeneous(velo_to_rect)
    centre_rect = transform_points(T, boxes[:, :3])
    ry = wrap_angle(-boxes[:, 6] - np.pi / 2)
    hwl = boxes[:, [5, 4, 3]]
    # bottom centre: move down by h/2 along the rect frame's +y (down)
    loc = centre_rect + np.stack([np.zeros(len(boxes)), hwl[:, 0] / 2, np.zeros(len(boxes))], axis=1)
    return loc, hwl, ry


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """LiDAR boxes (N, 7) -> corners (N, 8, 3). Order: bottom face (z-) counter-clockwise
    from (+l/2, +w/2), then the top face in the same order."""
    boxes = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
    x, y, z, l, w, h, yaw = (boxes[:, i] for i in range(7))
    sx = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * 0.5
    sy = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * 0.5
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * 0.5
    lx = l[:, None] * sx                                      # (N, 8) box frame
    ly = w[:, None] * sy
    lz = h[:, None] * sz
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([x[:, None] + c * lx - s * ly,
                     y[:, None] + s * lx + c * ly,
                     z[:, None] + lz], axis=-1)               # (N, 8, 3)


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M, N) bool: point n lies inside LiDAR box m (boundaries inclusive)."""
    points = np.asarray(points, dtype=np.float64)[None]       # (1, N, 3)
    boxes = np.atleast_2d(np.asarray(boxes, dtype=np.float64))[:, None]  # (M, 1, 7)
    d = points - boxes[..., :3]                               # (M, N, 3)
    c, s = np.cos(boxes[..., 6]), np.sin(boxes[..., 6])
    lx = c * d[..., 0] + s * d[..., 1]                        # into the box frame
    ly = -s * d[..., 0] + c * d[..., 1]
    return ((np.abs(lx) <= boxes[..., 3] / 2) & (np.abs(ly) <= boxes[..., 4] / 2)
            & (np.abs(d[..., 2]) <= boxes[..., 5] / 2))


def box_to_2d_bbox(boxes: np.ndarray, P: np.ndarray, velo_to_rect: np.ndarray,
                   img_w: int | None = None, img_h: int | None = None) -> np.ndarray:
    """Project LiDAR boxes' corners with a 3x4 projection P (KITTI: P2 @ rect) -> (N, 4)
    [x1, y1, x2, y2], clipped to the image when its size is given. Boxes must be in front."""
    corners = box_corners(boxes).reshape(-1, 3)
    rect = transform_points(velo_to_rect, corners)
    hom = np.concatenate([rect, np.ones((len(rect), 1))], axis=1) @ np.asarray(P, dtype=np.float64).T
    uv = (hom[:, :2] / hom[:, 2:3]).reshape(-1, 8, 2)
    bb = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    if img_w is not None:
        bb[:, [0, 2]] = np.clip(bb[:, [0, 2]], 0, img_w - 1)
    if img_h is not None:
        bb[:, [1, 3]] = np.clip(bb[:, [1, 3]], 0, img_h - 1)
    return bb


def wrap_angle(a):
    """Angle(s) to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


# --------------------------------------------------------------------------- labels
def downsample_labels(label: np.ndarray, factor: int, empty_threshold: float = 0.95) -> np.ndarray:
    """MonoScene's majority downsampling of a learning-id volume (X, Y, Z) uint8 by ``factor``.

    Vectorised; ``tests/test_geometry.py`` compares it with a per-block loop.
    """
    label = np.asarray(label)
    if factor == 1:
        return label.astype(np.uint8, copy=True)
    X, Y, Z = label.shape
    if X % factor or Y % factor or Z % factor:
        raise ValueError(f"label volume {label.shape} is not divisible by {factor}")
    s = factor
    blocks = label.reshape(X // s, s, Y // s, s, Z // s, s).transpose(0, 2, 4, 1, 3, 5)
    blocks = blocks.reshape(X // s, Y // s, Z // s, s ** 3).astype(np.int64)   # (x, y, z, s^3)
    counts = _bincount_last(blocks)                          # (x, y, z, 256)
    n0, n255 = counts[..., 0], counts[..., 255]
    empty_like = (n0 + n255) > empty_threshold * s ** 3
    sem = counts.copy()
    sem[..., 0] = -1
    sem[..., 255] = -1
    majority = np.argmax(sem, axis=-1)                       # smallest id on ties
    out = np.where(empty_like, np.where(n0 > n255, 0, 255), majority)
    return out.astype(np.uint8)


def _bincount_last(blocks: np.ndarray) -> np.ndarray:
    """Per-row bincount over the last axis with 256 bins: (..., n) int -> (..., 256) int32."""
    flat = blocks.reshape(-1, blocks.shape[-1])
    rows = np.repeat(np.arange(flat.shape[0]), flat.shape[1])
    counts = np.bincount(rows * 256 + flat.ravel(), minlength=flat.shape[0] * 256)
    return counts.reshape(blocks.shape[:-1] + (256,)).astype(np.int32)
