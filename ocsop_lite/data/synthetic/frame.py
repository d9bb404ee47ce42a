"""One synthetic frame: build the scene, render it, voxelise it, scan it, label it.

``generate_frame(seed, index, camera)`` returns numpy arrays only (``writer.py`` writes them
in the SemanticKITTI and KITTI-object formats).  Its stages are public, for callers that
build a frame their own way (e.g. at another resolution):

    render_camera(scene, camera, rng)      image, depth, pixel hits (the camera in the world frame)
    scan_lidar(scene, rng)                 the current pose's 64-beam scan (LiDAR frame)
    voxel_labels(scene)                    labels (LiDAR frame)
    drive_visibility(scene, labels, ...)   observed voxels (the drive + the camera), .occluded, .bin
    _kitti_objects(scene, camera, pid, sil) label_2 rows

The scene lives in two frames (``layout.py``): rays are cast in its world frame (flat street
plane), every label, box and point is in the LiDAR frame; ``Scene.world_Tr`` /
``Scene.to_world`` / ``Scene.to_lidar`` convert.

The paper says (Sec. IV-A): SemanticKITTI, 256x256x32 voxels of 0.2 m, cam-2 images cropped
to 1220x370, 19 semantic classes + empty + unknown; the detection branch is trained on KITTI
object boxes (Car, Pedestrian, Cyclist).  It says nothing about synthetic data: all of the
world is our choice.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ... import geometry
from ...config import FULL_DIMS, FULL_VOXEL_SIZE, VOXEL_ORIGIN
from ..kitti_object import KittiObject
from . import render as R
from . import visibility as V
from .cameras import Camera
from .layout import Scene, frame_rng, generate_scene
from .shapes import GROUND_Z, KITTI_TYPE, VEGETATION

# KITTI annotates the objects of the image that are within reach of its laser scanner (up to
# about 70-80 m; the farthest Truck of the shipped real samples is at 69 m) and marks the
# farther ones DontCare; we chose a camera depth of 70 m, the SemanticKITTI volume being 51.2 m
# deep (the data set keeps the boxes whose centre lies in the volume).
LABEL_MAX_DEPTH = 70.0


def _dontcare(bbox) -> KittiObject:
    return KittiObject(type="DontCare", truncated=-1.0, occluded=-1, alpha=-10.0, bbox=np.round(bbox, 2),
                       dims_hwl=np.array([-1.0, -1.0, -1.0]), location=np.array([-1000.0, -1000.0, -1000.0]),
                       rotation_y=-10.0)


def _kitti_objects(scene: Scene, cam: Camera, pid: np.ndarray, sil: dict, min_visible: int = 5):
    """KITTI label_2 objects (and their LiDAR boxes) of the objects the camera sees.

    3D box rounded to 0.01 (KITTI's precision); bbox = the projected corners (full P2,
    R0_rect = I) clipped to the image; truncated = 1 - clipped / unclipped bbox area;
    occluded from the render: 0 if >= 90 % of the unoccluded silhouette is visible, 1 if >= 40 %,
    else 2.  Objects with fewer than ``min_visible`` visible pixels, or with a corner less than
    0.1 m in front of the camera, are left out (as KITTI annotates what is in the image); those
    farther than LABEL_MAX_DEPTH (camera z) become DontCare rows (their 2D box only), as in
    KITTI.  The returned boxes (n, 7) and classes (n,) are those of the non-DontCare rows."""
    W, H = cam.size
    inst_of_pid = scene.prims.inst
    vis_inst = np.where(pid >= 0, inst_of_pid[np.maximum(pid, 0)], -1)
    counts = np.bincount(vis_inst[vis_inst >= 0].ravel(), minlength=len(scene.objects))
    out, dontcare, boxes, cls = [], [], [], []
    for ob in scene.objects:
        if counts[ob.inst] < min_visible or ob.inst not in sil:
            continue
        loc, hwl, ry = geometry.lidar_box_to_camera(ob.box[None], cam.Tr)
        loc, hwl, ry = np.round(loc[0], 2), np.round(hwl[0], 2), float(np.round(ry[0], 2))
        box = geometry.camera_box_to_lidar(loc[None], hwl[None], np.array([ry]), cam.Tr)[0]
        corners = geometry.box_corners(box[None])[0]
        hom = np.c_[geometry.transform_points(cam.Tr, corners), np.ones(8)] @ cam.P2.T
        if (hom[:, 2] < 0.1).any():
            continue
        raw = geometry.box_to_2d_bbox(box[None], cam.P2, cam.Tr)[0]
        clip = geometry.box_to_2d_bbox(box[None], cam.P2, cam.Tr, W, H)[0]
        if loc[2] > LABEL_MAX_DEPTH:
            dontcare.append(_dontcare(clip))
            continue
        area = (raw[2] - raw[0]) * (raw[3] - raw[1])
        carea = max(clip[2] - clip[0], 0) * max(clip[3] - clip[1], 0)
        trunc = float(np.clip(1.0 - carea / max(area, 1e-9), 0.0, 1.0))
        frac = counts[ob.inst] / max(sil[ob.inst][2].sum(), 1)
        occ = 0 if frac >= 0.9 else 1 if frac >= 0.4 else 2
        alpha = float(geometry.wrap_angle(ry - math.atan2(loc[0], loc[2])))
        out.append(KittiObject(type=KITTI_TYPE[ob.cls], truncated=round(trunc, 2), occluded=occ,
                               alpha=round(alpha, 2), bbox=np.round(clip, 2), dims_hwl=hwl, location=loc,
                               rotation_y=ry))
        boxes.append(box)
        cls.append(ob.cls)
    return out + dontcare, np.array(boxes).reshape(-1, 7), np.array(cls, dtype=np.int64)


FOLIAGE_DEPTH_VOXELS = 3     # LiDAR beams penetrate foliage: vegetation within 0.6 m of an observed voxel is observed
LIDAR_REFLECTIVITY = np.array([0, .7, .5, .5, .6, .6, .3, .35, .35, .12, .15, .25, .2, .3, .35, .3, .25, .3, .4, .9])


# --------------------------------------------------------------------------- stages
def render_camera(scene: Scene, camera: Camera, rng: np.random.Generator, *, shade: bool = True,
                  edge_rays: bool = True) -> dict:
    """The camera's picture of the scene, cast in the world frame (``Scene.world_Tr``).
    ``edge_rays``: the renderer's own edge supersampling (``render.shade(supersample=)``), for
    callers that supersample the whole picture themselves.

    Returns image (H, W, 3) uint8 (None unless ``shade``); depth (H, W) float32 z in the frame of Tr (0 = sky or beyond
    255 m); t, pid, nrm (the cast); sil (unoccluded silhouettes); hits (n, 3) the pixels' surface
    points in the LiDAR frame; origin, dirs (world frame rays)."""
    W, H = camera.size
    Trw = scene.world_Tr(camera.Tr)
    prims = scene.prims
    origin, dirs, z0 = R.camera_rays(camera.P2, Trw, W, H)
    rects = [[tuple(r)] for r in R.camera_rects(prims, camera.P2, Trw, W, H)]
    t, pid, nrm, sil = R.cast(origin, dirs, prims, rects, GROUND_Z, silhouettes=True)
    depth = np.where(np.isfinite(t), t + z0, 0.0).astype(np.float32)
    depth[depth > 255.0] = 0.0                       # beyond the KITTI depth PNG's range: no value
    image = None
    if shade:
        image = R.shade(scene, origin, dirs, t, pid, nrm, rng, GROUND_Z, supersample=edge_rays)
    hit = np.isfinite(t)
    hits = scene.to_lidar(origin + t[hit][:, None].astype(np.float64) * dirs[hit])
    return dict(image=image, depth=depth, t=t, pid=pid, nrm=nrm, sil=sil, hits=hits, origin=origin, dirs=dirs)


def scan_lidar(scene: Scene, rng: np.random.Generator, n_cols: int = R.LIDAR_COLS) -> dict:
    """The 64-beam scan of the current pose (LiDAR frame; cast in the world frame).

    Returns scan (N, 4) float32 x y z intensity; points (N, 3) float64; range_img (64, C) float32
    (no return: LIDAR_MAX_RANGE)."""
    vp = np.asarray(scene.drive[0], np.float64)
    ldirs = R.lidar_rays(n_cols)                                                     # (64, C, 3) LiDAR frame
    rects = R.lidar_rects(scene.lidar_prims, vp, n_cols)
    lt, lpid, _, _ = R.cast(scene.to_world(vp), scene.to_world(ldirs), scene.prims, rects, GROUND_Z,
                            normals=False, max_dist=R.LIDAR_MAX_RANGE)
    hits = np.isfinite(lt)
    pts = vp + lt[hits][:, None].astype(np.float64) * ldirs[hits]                  # (N, 3) LiDAR frame
    pw = scene.to_world(pts)
    hp = lpid[hits]
    cls = np.where(hp >= 0, scene.prims.cls[np.maximum(hp, 0)], scene.road.ground_class(pw[:, 0], pw[:, 1]))
    inten = np.clip(LIDAR_REFLECTIVITY[cls] * (1.0 - 0.004 * lt[hits]) + rng.normal(0, 0.02, len(cls)), 0, 1)
    return dict(scan=np.c_[pts, inten].astype(np.float32), points=pts,
                range_img=np.where(hits, lt, R.LIDAR_MAX_RANGE).astype(np.float32))


def voxel_labels(scene: Scene, dims=FULL_DIMS, size=FULL_VOXEL_SIZE, origin=VOXEL_ORIGIN) -> np.ndarray:
    """Learning ids (X, Y, Z) of the scene in the LiDAR frame (``visibility.voxelise``)."""
    return V.voxelise(scene.lidar_prims, scene.road, dims, size, origin, tilt=scene.tilt)


def drive_visibility(scene: Scene, labels: np.ndarray, depth: np.ndarray, camera: Camera, cam_hits: np.ndarray,
                     scan: dict, dims=FULL_DIMS, size=FULL_VOXEL_SIZE, origin=VOXEL_ORIGIN,
                     sensor_rows: int = V.SENSOR_ROWS, sensor_cols: int = V.SENSOR_COLS) -> dict:
    """What the drive observed, on the grid (dims, size, origin) of ``labels``.

    observed (X, Y, Z): SemanticKITTI's line-of-sight rule (``visibility`` module docstring) from
    every pose of ``scene.drive`` (``observe_from_drive``), the current 64-beam scan and the camera
    (free space in front of ``depth`` and the pixels' surfaces ``cam_hits``), never underground
    or inside a solid (``never_observed``), then foliage penetration; occluded (X, Y, Z): inside
    the current scan's beams, behind its first surface; bin (X, Y, Z): holding a point of it."""
    n_vox = int(np.prod(dims))
    kw = dict(dims=dims, size=size, origin=origin)
    hopeless = V.never_observed(labels).reshape(-1)
    vp0 = scene.drive[0]
    seen, behind = V.observed_by_lidar(scan["range_img"], vp0, return_behind=True, **kw)
    observed = seen.reshape(-1) & ~hopeless
    observed |= V.observed_by_camera(depth, camera.P2 @ camera.Tr, camera.Tr, **kw).reshape(-1) & ~hopeless
    flat = V.points_to_flat_index(scan["points"], **kw)
    bin_mask = np.zeros(n_vox, dtype=bool)
    bin_mask[flat] = True
    occluded = behind.reshape(-1) & ~bin_mask
    observed[flat] = True
    observed[V.points_to_flat_index(cam_hits, **kw)] = True
    observe_from_drive(scene, observed, hopeless, dims, size, origin, sensor_rows, sensor_cols)
    foliage_steps = max(1, round(FOLIAGE_DEPTH_VOXELS * FULL_VOXEL_SIZE / size))
    observed = V.penetrate_foliage(observed.reshape(dims), labels == VEGETATION, foliage_steps)
    return dict(observed=observed, occluded=occluded.reshape(dims), bin=bin_mask.reshape(dims))


def observe_from_drive(scene: Scene, observed: np.ndarray, hopeless: np.ndarray, dims=FULL_DIMS,
                       size=FULL_VOXEL_SIZE, origin=VOXEL_ORIGIN, sensor_rows: int = V.SENSOR_ROWS,
                       sensor_cols: int = V.SENSOR_COLS) -> None:
    """Add to ``observed`` (flat (X*Y*Z,) bool, updated in place) what a line of sight from each pose
    of ``scene.drive`` reaches (``visibility.observed_by_sensor``, never a ``hopeless`` voxel) and
    the voxels its rays end in.  Occluders: the primitives that reach into the volume, and the
    ground; a ray's hit above OCCLUDER_TOP_Z does not count (SemanticKITTI's scans have no point
    up there)."""
    prims_l = scene.lidar_prims
    keep = V.reaches_volume(prims_l, dims, size, origin)
    sdirs = V.sensor_rays(sensor_rows, sensor_cols)                               # (rows, cols, 3) LiDAR frame
    sdirs_w = scene.to_world(sdirs)
    sdirs_norm = np.linalg.norm(sdirs_w, axis=-1)                                 # (rows, cols): one for all poses
    XY, Z = dims[0] * dims[1], dims[2]
    obs2, hop2 = observed.reshape(XY, Z), hopeless.reshape(XY, Z)
    for vp in scene.drive:
        columns = np.flatnonzero((~(obs2 | hop2)).any(axis=1))                      # columns with work left
        if not len(columns):
            break
        rects = V.sensor_rects(prims_l, vp, sensor_rows, sensor_cols, keep=keep)
        st, _, _, _ = R.cast(scene.to_world(vp), sdirs_w, scene.prims, rects, GROUND_Z, normals=False,
                             dir_norm=sdirs_norm)
        st[vp[2] + st * sdirs[..., 2] > V.OCCLUDER_TOP_Z] = np.inf                  # above the scans' reach
        hit = np.isfinite(st)
        hr = np.where(hit, st, 2 * V.SENSOR_RANGE).astype(np.float32)              # horizontal distances
        obs2[columns] |= V.observed_by_sensor(hr, vp, dims, size, origin, columns=columns) & ~hop2[columns]
        observed[V.ray_ends_to_flat_index(vp, st[hit], sdirs[hit], dims, size, origin)] = True


def generate_frame(seed: int, index: int, camera: Camera) -> dict:
    """Build, render and label one frame.  Returns numpy arrays (no files written):

    image (H, W, 3) uint8 RGB; depth (H, W) float32 z in the frame of Tr (0 = sky);
    labels (256, 256, 32) uint8 learning ids; invalid, occluded, bin (256, 256, 32) bool;
    scan (N, 4) float32 x, y, z, intensity of the current pose; kitti (list of KittiObject, the
    DontCare rows last); boxes (n, 7) LiDAR boxes of the non-DontCare rows of ``kitti``; box_cls
    (n,) their learning ids; scene; pid (H, W) the primitive seen at each pixel; timings (s).
    """
    tm = {}
    t0 = time.perf_counter()
    rng = frame_rng(seed, index)
    scene = generate_scene(rng)
    tm["scene"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cam = render_camera(scene, camera, rng)
    tm["camera"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    labels = voxel_labels(scene)
    tm["voxelise"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    scan = scan_lidar(scene, rng)
    vis = drive_visibility(scene, labels, cam["depth"], camera, cam["hits"], scan)
    tm["visibility"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    kitti, boxes, box_cls = _kitti_objects(scene, camera, cam["pid"], cam["sil"])
    tm["boxes"] = time.perf_counter() - t0
    return dict(image=cam["image"], depth=cam["depth"], labels=labels, invalid=~vis["observed"],
                occluded=vis["occluded"], bin=vis["bin"], scan=scan["scan"], kitti=kitti, boxes=boxes,
                box_cls=box_cls, scene=scene, pid=cam["pid"], timings=tm)
