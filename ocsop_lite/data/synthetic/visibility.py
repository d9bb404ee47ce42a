"""Voxels and visibility for the synthetic street world: labels, and what the sensors observed.

* ``voxelise``: the primitives of ``shapes.Prims`` evaluated at voxel centres, each over its
  own bounding box only.  A voxel is occupied when it overlaps a primitive (approximated by
  testing the voxel centre against the primitive grown by the voxel's half extent along each
  local axis), i.e. the surface voxelisation SemanticKITTI's point accumulation gives, so a
  surface point the camera sees lies in a voxel that holds the surface's class.  The ground is
  a height field: in every column the voxel holding the ground surface (the street plane, +
  the kerb height where ``Road.raised``; tilted in the LiDAR frame) gets the ground class there,
  the voxels below it stay empty, as SemanticKITTI's (its ground voxels hold the points of the
  surface, one layer thick: the road in layer 1, a sidewalk of kerb >= 0.13 m in layer 2).  The
  raised-ground slabs (static boxes of a ground class) are how the renderer sees that height
  field and are not voxelised themselves; the other primitives are written after the ground,
  static world first, objects last.
* ``observed_by_lidar`` / ``observed_by_camera`` / ``observed_by_sensor``: range-image shadow
  tests.  A voxel is observed from a viewpoint when the ray towards its centre ends no earlier
  than the centre (free space) or when a hit point of that viewpoint lies in it (surface).
  ``observed_by_lidar`` is the 64-beam LiDAR (the current scan's ``.occluded``);
  ``observed_by_sensor`` is the line-of-sight test of SemanticKITTI's ``.invalid`` (below).
* ``never_observed``: underground and inside-solid voxels, which no line of sight reaches.
* ``penetrate_foliage``: LiDAR beams pass between leaves.

SemanticKITTI's ``.invalid`` (its voxelizer, ``VoxelGrid::updateInvalid``): a voxel is invalid
when, from every scan position of the sequence used for the frame, the straight line from the
voxel to the sensor meets an occupied voxel of the grid first; occupied voxels are never
invalid; only the grid's own voxels occlude, and there is no beam pattern in the test (a voxel
high above the street is valid when the line to some pose is clear).  We follow it with a
virtual panoramic sensor per pose of the drive: rows uniform in tan(elevation) from
SENSOR_TAN[0] (+30 deg) to SENSOR_TAN[1] (-40 deg), SENSOR_COLS columns, cast against the
primitives that reach into the volume (the grid's occluders) and the ground; a voxel is
observed when the line to it is free up to its centre (within half a voxel diagonal), or a ray
ends in it.  The 64-beam LiDAR of the current pose still makes the scan, ``.bin`` and
``.occluded``.
"""
from __future__ import annotations

import math

import numpy as np

from ...config import FULL_DIMS, FULL_VOXEL_SIZE, VOXEL_ORIGIN
from .render import LIDAR_EL, LIDAR_EL_STEP, footprint_bounds, panorama_rects
from .shapes import GROUND_Z, OTHER_GROUND, PARKING, ROAD, SIDEWALK, TERRAIN

GROUND_CLASSES = (ROAD, PARKING, SIDEWALK, OTHER_GROUND, TERRAIN)
SENSOR_TAN = (math.tan(math.radians(30.0)), math.tan(math.radians(-40.0)))    # top and bottom row
# 96 rows (tan step 0.0149: 0.85 deg at the horizon, 0.5 deg at -40 deg) x 512 columns (0.7 deg):
# against 160 x 1024, 1.5 % of the voxels change state and the unknown share by < 0.7 points
# (three frames), at well under half the casting cost.
SENSOR_ROWS = 96
SENSOR_COLS = 512
SENSOR_RANGE = 200.0         # metres (horizontal): beyond, a line of sight counts as free
# SemanticKITTI's occluders are voxels holding points of its 64-beam scans, whose top beam
# (+2 deg) reaches about 2 m above the sensor within the volume's reach: nothing higher occludes
# (its grids' layers above z = 2 m are 0-2 % invalid).  A sensor ray that hits a surface above
# OCCLUDER_TOP_Z (LiDAR frame) is free: it only climbs further after the hit.
OCCLUDER_TOP_Z = 2.0


# --------------------------------------------------------------------------- voxels
def _axes(dims=FULL_DIMS, size=FULL_VOXEL_SIZE, origin=VOXEL_ORIGIN):
    return [origin[i] + (np.arange(dims[i]) + 0.5) * size for i in range(3)]


def inside_unit(kind: int, q: np.ndarray, grow: np.ndarray) -> np.ndarray:
    """bool (...): local points q (..., 3) inside the unit shape grown by ``grow`` (3,) (local units)."""
    q = np.asarray(q)
    return inside_unit_xyz(kind, q[..., 0], q[..., 1], q[..., 2], grow)


def inside_unit_xyz(kind: int, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray, grow: np.ndarray) -> np.ndarray:
    """``inside_unit`` with the local coordinates given one axis at a time (three arrays of one
    shape): the same comparisons and the same sums, in the same order, without (..., 3) arrays."""
    g = 1.0 + np.asarray(grow, np.float64)
    if kind == 0:
        m = np.abs(qx) <= g[0]
        m &= np.abs(qy) <= g[1]
        m &= np.abs(qz) <= g[2]
        return m
    if kind == 1:
        return ((qx / g[0]) ** 2 + (qy / g[1]) ** 2 <= 1.0) & (np.abs(qz) <= g[2])
    return (qx / g[0]) ** 2 + (qy / g[1]) ** 2 + (qz / g[2]) ** 2 <= 1.0


def voxel_grow(prims, n: int, size=FULL_VOXEL_SIZE) -> np.ndarray:
    """Growth (3,) of primitive n, in its local unit coordinates, such that a voxel whose centre
    lies in the grown shape overlaps the shape (and, up to corner cases, vice versa).

    Box faces: the voxel cube's support along each local axis, 0.5 size |R_k|_1 (exact for the
    face planes).  Cylinder sides: the voxel's half diagonal across the axis (0.5 size sqrt 2
    for a vertical axis, 0.5 size sqrt 3 otherwise); its caps: the cube's support along the
    axis.  Ellipsoids: the voxel's half diagonal 0.5 size sqrt 3 on every semi-axis.  Growth in
    metres is divided by the half extents."""
    R = prims.R[n]
    h = 0.5 * size
    kind = int(prims.kind[n])
    if kind == 0:
        g = h * np.abs(R).sum(axis=0)
    elif kind == 1:
        radial = h * (math.sqrt(2.0) if abs(R[2, 2]) > 0.999 else math.sqrt(3.0))
        g = np.array([radial, radial, h * np.abs(R[:, 2]).sum()])
    else:
        g = np.full(3, h * math.sqrt(3.0))
    return g / prims.half[n]


def street_plane_z(x, y, tilt=None, ground_z: float | None = None) -> np.ndarray:
    """Height in the LiDAR frame of the street plane (z = ``ground_z`` in the world frame,
    p_w = tilt @ p_l) above LiDAR-frame (x, y)."""
    T = np.eye(3) if tilt is None else np.asarray(tilt, np.float64)
    g = GROUND_Z if ground_z is None else ground_z
    return (g - T[2, 0] * np.asarray(x) - T[2, 1] * np.asarray(y)) / T[2, 2]


def is_ground_slab(prims) -> np.ndarray:
    """bool (P,): the raised-ground slabs of ``layout.ground_slabs`` (static boxes of a ground class)."""
    return (prims.inst < 0) & (prims.kind == 0) & np.isin(prims.cls, GROUND_CLASSES)


def voxelise(prims, road, dims=FULL_DIMS, size=FULL_VOXEL_SIZE, origin=VOXEL_ORIGIN, ground_z=None, *, tilt=None):
    """Learning ids (X, Y, Z) uint8 of the scene.  ``prims`` in the LiDAR frame (``Scene.lidar_prims``),
    ``tilt`` = ``Scene.tilt`` (LiDAR -> world; None: identity), ``ground_z`` the street plane's
    world height (None: GROUND_Z).  Per column the voxel holding the ground surface (the street
    plane, + ``road.kerb`` where ``road.raised`` at the column's centre) gets the ground class
    there (``road.ground_class`` in world coordinates), and where a kerb crosses the column (its
    corners disagree on ``raised``) every layer from the plane's to the raised ground's; then the
    primitives except the ground slabs (``is_ground_slab``), static world first and objects last
    (objects win where they touch)."""
    xs, ys, zs = _axes(dims, size, origin)
    labels = np.zeros(dims, dtype=np.uint8)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")                                    # (X, Y)
    gz = street_plane_z(gx, gy, tilt, ground_z)
    T = np.eye(3) if tilt is None else np.asarray(tilt, np.float64)
    wx = T[0, 0] * gx + T[0, 1] * gy + T[0, 2] * gz                                # world (x, y) of the plane point
    wy = T[1, 0] * gx + T[1, 1] * gy + T[1, 2] * gz
    raised = road.raised(wx, wy)                                                    # (X, Y)
    k_low = np.floor((gz - origin[2]) / size).astype(np.int64)                      # street plane's layer
    k_high = np.floor((gz + road.kerb / T[2, 2] - origin[2]) / size).astype(np.int64)   # raised ground's
    k = np.where(raised, k_high, k_low)
    # a kerb crossing the column's footprint (its corners disagree on "raised"): the kerb face
    # spans the layers from the street plane's to the raised ground's
    cx, cy = np.meshgrid(origin[0] + np.arange(dims[0] + 1) * size, origin[1] + np.arange(dims[1] + 1) * size,
                         indexing="ij")                                             # (X+1, Y+1) corners
    cz = street_plane_z(cx, cy, tilt, ground_z)
    rc = road.raised(T[0, 0] * cx + T[0, 1] * cy + T[0, 2] * cz, T[1, 0] * cx + T[1, 1] * cy + T[1, 2] * cz)
    corners = np.stack([rc[:-1, :-1], rc[1:, :-1], rc[:-1, 1:], rc[1:, 1:]])       # (4, X, Y)
    kerb = (corners != raised[None]).any(axis=0)
    cls = road.ground_class(wx, wy)                                                 # (X, Y)
    for lo_k, hi_k, m in ((k, k, ~kerb), (np.minimum(k_low, k_high), np.maximum(k_low, k_high), kerb)):
        for kk in range(int(lo_k[m].min(initial=0)), int(hi_k[m].max(initial=-1)) + 1):
            sel = m & (lo_k <= kk) & (kk <= hi_k) & (0 <= kk) & (kk < dims[2])
            labels[sel, kk] = cls[sel]
    skip = is_ground_slab(prims)
    lo, hi = prims.aabb()
    A = prims.A
    order = np.concatenate([np.nonzero((prims.inst < 0) & ~skip)[0], np.nonzero(prims.inst >= 0)[0]])
    org = np.asarray(origin)
    for n in order:
        pad = 0.5 * size
        i0 = np.maximum(np.floor((lo[n] - pad - org) / size).astype(int), 0)
        i1 = np.minimum(np.ceil((hi[n] + pad - org) / size).astype(int) + 1, dims)
        if (i1 <= i0).any():
            continue
        px = xs[i0[0]:i1[0]] - prims.centre[n, 0]
        py = ys[i0[1]:i1[1]] - prims.centre[n, 1]
        pz = zs[i0[2]:i1[2]] - prims.centre[n, 2]
        An = A[n]
        # q = A (p - c), separable, one local axis at a time: (x, 1, 1) + (1, y, 1) + (1, 1, z)
        px3, py3, pz3 = px[:, None, None], py[None, :, None], pz[None, None, :]
        qx, qy, qz = (px3 * An[k, 0] + py3 * An[k, 1] + pz3 * An[k, 2] for k in range(3))   # (x, y, z) each
        m = inside_unit_xyz(int(prims.kind[n]), qx, qy, qz, voxel_grow(prims, n, size))
        if m.any():
            sub = labels[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
            sub[m] = prims.cls[n]
    return labels


def points_to_flat_index(points: np.ndarray, dims=FULL_DIMS, size=FULL_VOXEL_SIZE, origin=VOXEL_ORIGIN):
    """Flat (X, Y, Z) C-order voxel index of points (N, 3) inside the grid."""
    f = (np.asarray(points, np.float64) - np.asarray(origin, np.float64)) / size     # (N, 3) voxel units
    np.floor(f, out=f)
    return _flat_index_of_cells(f[:, 0], f[:, 1], f[:, 2], dims)


def ray_ends_to_flat_index(viewpoint, t: np.ndarray, dirs: np.ndarray, dims=FULL_DIMS, size=FULL_VOXEL_SIZE,
                           origin=VOXEL_ORIGIN) -> np.ndarray:
    """``points_to_flat_index(viewpoint + t[:, None] * dirs)`` for ray ends: ``t`` (N,) float64,
    ``dirs`` (N, 3), one axis at a time (no (N, 3) temporaries); the same float64 operations in
    the same order, so the same indices (tested)."""
    t = np.asarray(t, np.float64)
    dirs = np.asarray(dirs)
    cells = []
    for ax in range(3):
        f = (float(viewpoint[ax]) + t * dirs[:, ax].astype(np.float64) - float(origin[ax])) / size   # (N,)
        cells.append(np.floor(f, out=f))
    return _flat_index_of_cells(*cells, dims)


def _flat_index_of_cells(x: np.ndarray, y: np.ndarray, z: np.ndarray, dims) -> np.ndarray:
    """Flat C-order index of the floored voxel coordinates x, y, z (N,) float64 that lie inside
    ``dims`` (the bounds tested on the floats: no (N, 3) ints, no reduction)."""
    ok = (x >= 0) & (x < dims[0]) & (y >= 0) & (y < dims[1]) & (z >= 0) & (z < dims[2])
    xi, yi, zi = (c[ok].astype(np.int64) for c in (x, y, z))
    return (xi * dims[1] + yi) * dims[2] + zi


# --------------------------------------------------------------------------- visibility
def observed_by_lidar(range_img: np.ndarray, viewpoint, dims=FULL_DIMS, size=FULL_VOXEL_SIZE,
                      origin=VOXEL_ORIGIN, tol: float | None = None, candidates: np.ndarray | None = None,
                      return_behind: bool = False):
    """Voxel centres that the range image (64, C) from ``viewpoint`` passes through: inside the
    beams' elevation span and no farther than the hit (+ ``tol``, half the voxel's diagonal by
    default) of the nearest beam and column.  Rays without a return have range
    LIDAR_MAX_RANGE.  Returns bool (X, Y, Z), or bool (n,) for the flat ``candidates`` (n,);
    with ``return_behind`` also the voxels inside the beams' span but behind the hit (occluded)."""
    tol = 0.5 * math.sqrt(3) * size if tol is None else tol
    C = range_img.shape[1]
    xs, ys, zs = (a.astype(np.float32) for a in _axes(dims, size, origin))
    vx, vy, vz = (float(v) for v in viewpoint)
    if candidates is None:
        dx = (xs - vx)[:, None]                                                      # (X, 1)
        dy = (ys - vy)[None, :]                                                      # (1, Y)
        rxy = np.sqrt(dx * dx + dy * dy)[..., None]                                  # (X, Y, 1)
        az = np.arctan2(dy, dx)[..., None]                                           # (X, Y, 1)
        dz = (zs - vz)[None, None, :]                                                # (1, 1, Z)
    else:
        i, rem = np.divmod(candidates, dims[1] * dims[2])
        j, k = np.divmod(rem, dims[2])
        dx, dy, dz = xs[i] - vx, ys[j] - vy, zs[k] - vz                              # (n,)
        rxy = np.sqrt(dx * dx + dy * dy)
        az = np.arctan2(dy, dx)
    col = ((az + math.pi) * (C / (2 * math.pi))).astype(np.int32) % C
    el = np.arctan2(dz, rxy)                                                         # float32
    row = np.rint((float(LIDAR_EL[0]) - el) * (1.0 / LIDAR_EL_STEP)).astype(np.int32)
    valid = (row >= 0) & (row < range_img.shape[0])
    flat = np.clip(row, 0, range_img.shape[0] - 1) * C + col                         # (X, Y, Z) or (n,)
    hit = np.take(range_img.reshape(-1), flat)
    r = np.sqrt(rxy * rxy + dz * dz)
    front = r <= hit + np.float32(tol)
    if return_behind:
        return valid & front, valid & ~front
    return valid & front


def observed_by_camera(depth: np.ndarray, M: np.ndarray, Tr: np.ndarray, dims=FULL_DIMS, size=FULL_VOXEL_SIZE,
                       origin=VOXEL_ORIGIN, tol: float | None = None) -> np.ndarray:
    """bool (X, Y, Z): voxel centres in the image (full P2 projection ``M`` = P2 @ Tr) whose
    z (frame of Tr) is at most the rendered depth at their nearest pixel (+ ``tol``); pixels
    without a hit (sky, depth 0) are free space to infinity."""
    tol = 0.5 * math.sqrt(3) * size if tol is None else tol
    H, W = depth.shape
    xs, ys, zs = (a.astype(np.float32) for a in _axes(dims, size, origin))

    def lin(row):   # row . [x, y, z, 1] on the grid, separable -> (X, Y, Z) float32
        r = [float(v) for v in row]
        return ((r[0] * xs + r[3])[:, None, None] + (r[1] * ys)[None, :, None]) + (r[2] * zs)[None, None, :]

    w = lin(M[2])
    ok = w > 0.05
    inv = 1.0 / np.where(ok, w, 1.0)
    u = np.rint(lin(M[0]) * inv)
    v = np.rint(lin(M[1]) * inv)
    inimg = ok & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    flat = np.where(inimg, v * W + u, 0).astype(np.int32)
    d = np.take(depth.reshape(-1), flat)
    z = lin(Tr[2])
    return inimg & ((d == 0) | (z <= d + np.float32(tol)))


def sensor_rays(rows: int = SENSOR_ROWS, cols: int = SENSOR_COLS) -> np.ndarray:
    """Directions (rows, cols, 3) float32 of the virtual panoramic sensor: row r has
    tan(elevation) = SENSOR_TAN[0] + r (SENSOR_TAN[1] - SENSOR_TAN[0]) / (rows - 1), column c
    azimuth -pi + (c + 0.5) 2 pi / cols; the horizontal part is a unit vector, so a hit's ray
    parameter is its horizontal distance."""
    tan = np.linspace(SENSOR_TAN[0], SENSOR_TAN[1], rows)
    az = -math.pi + (np.arange(cols) + 0.5) * (2 * math.pi / cols)
    d = np.empty((rows, cols, 3), np.float64)
    d[..., 0] = np.cos(az)[None, :]
    d[..., 1] = np.sin(az)[None, :]
    d[..., 2] = tan[:, None]
    return d.astype(np.float32)


def sensor_rects(prims, viewpoint, rows: int = SENSOR_ROWS, cols: int = SENSOR_COLS,
                 keep: np.ndarray | None = None) -> list[list[tuple[int, int, int, int]]]:
    """``render.lidar_rects`` for the virtual sensor: per primitive the (one or two, across the
    azimuth seam) [r0, r1, c0, c1] rectangles of rays that can hit it, from its axis-aligned
    bounds (conservative); an empty list where ``keep`` (P,) is False or it is out of range.

    All primitives at once in float64 numpy (a drive casts this once per pose); the same
    formulas as the per-primitive loop of ``tests/test_synthetic.py``'s reference (there in
    Python floats with ``math``), with which it is compared on random and street scenes: equal up
    to the rounding of numpy's ``hypot`` / ``arctan2`` against ``math``'s (conservative either way)."""
    x0, y0, z0, x1, y1, z1, rmin, rmax = footprint_bounds(prims, viewpoint)
    keep = np.ones(len(x0), bool) if keep is None else np.asarray(keep, bool)
    t0 = float(SENSOR_TAN[0])
    step = float((SENSOR_TAN[0] - SENSOR_TAN[1]) / (rows - 1))
    above = rmin < 1e-6                                  # the viewpoint is above or below it: all azimuths
    with np.errstate(divide="ignore", invalid="ignore"):
        tan_hi = np.where(above, np.where(z1 > 0, np.inf, z1 / rmax), z1 / np.where(z1 > 0, rmin, rmax))
        tan_lo = np.where(above, np.where(z0 < 0, -np.inf, z0 / rmax), z0 / np.where(z0 < 0, rmin, rmax))
        r0 = np.where(np.isfinite(tan_hi), np.clip(np.floor((t0 - tan_hi) / step), 0, rows), 0)
        r1 = np.where(np.isfinite(tan_lo), np.clip(np.ceil((t0 - tan_lo) / step) + 1, 0, rows), rows)
    live = keep & (rmin <= SENSOR_RANGE) & (r1 > r0)
    return panorama_rects(x0, x1, y0, y1, r0.astype(np.int64), r1.astype(np.int64), live, above, cols)


def reaches_volume(prims, dims=FULL_DIMS, size=FULL_VOXEL_SIZE, origin=VOXEL_ORIGIN) -> np.ndarray:
    """bool (P,): primitives whose bounds meet the volume (SemanticKITTI's occluders are the grid's
    own voxels)."""
    lo, hi = prims.aabb()
    vlo = np.asarray(origin, np.float64)
    vhi = vlo + np.asarray(dims) * size
    return ((hi >= vlo) & (lo <= vhi)).all(axis=1)


def observed_by_sensor(hrange: np.ndarray, viewpoint, dims=FULL_DIMS, size=FULL_VOXEL_SIZE, origin=VOXEL_ORIGIN,
                       tol: float | None = None, columns: np.ndarray | None = None) -> np.ndarray:
    """Voxel centres whose line of sight from ``viewpoint`` is free: ``hrange`` (rows, cols) holds the
    horizontal distance to the first hit of each ray of ``sensor_rays`` (no hit: >= SENSOR_RANGE),
    and a centre is observed when it lies within the rows' span and its horizontal distance is at
    most that of the nearest ray's hit + ``tol`` (half the voxel's diagonal by default).
    Returns bool (X, Y, Z), or (n, Z) for the flat (X, Y) column indices ``columns`` (n,)."""
    tol = 0.5 * math.sqrt(3) * size if tol is None else tol
    rows, C = hrange.shape
    xs, ys, zs = (a.astype(np.float64) for a in _axes(dims, size, origin))
    vx, vy, vz = (float(v) for v in viewpoint)
    whole = columns is None
    if whole:
        columns = np.arange(dims[0] * dims[1])
    i, j = np.divmod(np.asarray(columns, np.int64), dims[1])
    dx, dy = xs[i] - vx, ys[j] - vy                                                   # (n,)
    rxy = np.sqrt(dx * dx + dy * dy)
    col = ((np.arctan2(dy, dx) + math.pi) * (C / (2 * math.pi))).astype(np.int32) % C
    step = (SENSOR_TAN[0] - SENSOR_TAN[1]) / (rows - 1)
    inv = (1.0 / (np.maximum(rxy, 1e-6) * step)).astype(np.float32)                 # (n,)
    dz = (zs - vz).astype(np.float32)                                                 # (Z,)
    # row + 1 of the nearest ray, clamped into the sentinel rows 0 and rows + 1 (never observed)
    rowf = np.float32(SENSOR_TAN[0] / step + 1.5) - dz[None, :] * inv[:, None]       # (n, Z)
    np.clip(rowf, 0.0, rows + 1.0, out=rowf)
    flat = rowf.astype(np.int32)
    flat *= C
    flat += col[:, None]
    padded = np.full((rows + 2, C), -np.inf, np.float32)
    padded[1:-1] = hrange
    hit = np.take(padded.reshape(-1), flat)
    seen = (rxy - tol).astype(np.float32)[:, None] <= hit
    return seen.reshape(dims) if whole else seen


def _runs(values) -> list[tuple[int, int]]:
    """Sorted integers as runs (first, last) of consecutive values."""
    out: list[list[int]] = []
    for v in sorted(set(int(x) for x in values)):
        if out and v == out[-1][1] + 1:
            out[-1][1] = v
        else:
            out.append([v, v])
    return [(a, b) for a, b in out]


GROUND_RUNS = _runs(GROUND_CLASSES)          # (9, 12), (17, 17)


def is_ground_class(labels: np.ndarray) -> np.ndarray:
    """``np.isin(labels, GROUND_CLASSES)``; for uint8 labels one unsigned range test per run of
    consecutive ids (``labels - first <= last - first`` wraps below ``first``), about 4x faster."""
    labels = np.asarray(labels)
    if labels.dtype != np.uint8:
        return np.isin(labels, GROUND_CLASSES)
    out = None
    for a, b in GROUND_RUNS:
        m = (labels - np.uint8(a)) <= np.uint8(b - a)
        out = m if out is None else (out | m)
    return out


def never_observed(labels: np.ndarray) -> np.ndarray:
    """bool (X, Y, Z): voxels no line of sight can reach: below the lowest ground-class voxel of
    their column (underground; the ground occludes them from every viewpoint) or occupied with
    all six neighbours occupied (inside a solid).  SemanticKITTI's rule gives both invalid."""
    X, Y, Z = labels.shape
    if not labels.any():                                                               # nothing occludes
        return np.zeros(labels.shape, dtype=bool)
    ground = is_ground_class(labels)
    has = ground.any(axis=2)
    k0 = np.where(has, np.argmax(ground, axis=2), 0)                                  # (X, Y)
    under = np.arange(Z)[None, None, :] < k0[..., None]
    occ = labels != 0
    inner = occ.copy()
    inner[0] = inner[-1] = False
    inner[:, 0] = inner[:, -1] = False
    inner[:, :, 0] = inner[:, :, -1] = False
    inner[1:] &= occ[:-1]
    inner[:-1] &= occ[1:]
    inner[:, 1:] &= occ[:, :-1]
    inner[:, :-1] &= occ[:, 1:]
    inner[:, :, 1:] &= occ[:, :, :-1]
    inner[:, :, :-1] &= occ[:, :, 1:]
    return under | inner


def penetrate_foliage(observed: np.ndarray, foliage: np.ndarray, steps: int) -> np.ndarray:
    """Grow ``observed`` (X, Y, Z) into ``foliage`` voxels by ``steps`` 6-neighbour steps.

    LiDAR beams pass between leaves, so SemanticKITTI's accumulated scans observe the inside of
    bushes and crowns (its vegetation is volumetric, 39 % of the labelled voxels); a solid
    primitive would only show its shell.  We chose a 0.6 m penetration depth (3 voxels)."""
    obs = observed.copy()
    if not foliage.any():
        return obs
    for _ in range(steps):
        g = obs.copy()
        g[1:] |= obs[:-1]
        g[:-1] |= obs[1:]
        g[:, 1:] |= obs[:, :-1]
        g[:, :-1] |= obs[:, 1:]
        g[:, :, 1:] |= obs[:, :, :-1]
        g[:, :, :-1] |= obs[:, :, 1:]
        obs |= g & foliage
    return obs
