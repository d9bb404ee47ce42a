"""Ray casting and shading for the synthetic street world: camera and LiDAR rays, culling,
shadow rays, the image.

Everything here works on the primitives of ``shapes.Prims`` (unit box / cylinder /
ellipsoid under an affine map q = A (p - c)) and the ground plane z = GROUND_Z:

* ``cast``: analytic ray/primitive intersection for a grid of rays with one origin (a camera
  image or a LiDAR range image).  Each primitive is tested only against the rays of its
  screen-space rectangle (``camera_rects`` / ``lidar_rects``, conservative bounds), so a frame
  costs a few hundred small batched numpy operations instead of a march through the grid
  (which costs ~10 s a frame, design note).  The LiDAR and the drive's sensor give thousands of
  small (primitive, column span) pairs: ``cast`` tests those in one ``intersect`` per shape
  kind and resolves the nearest hit with the same tie rule as testing them in turn
  (``_nearest_hits``; bit for bit the same frames, tested), which took the drive's visibility
  from 0.31 to 0.23 s a lite frame; pairs above BIG_PAIR rays (a camera's rectangles) are
  still tested in turn, where batching only copies.  ``cast_list`` does the same for a list of
  rays (the supersampling rays), culled through ``RayBins``, one primitive at a time (a few
  hundred calls: batching them measured slower).
* ``occluded_towards``: shadow rays, any hit, from many origins along one direction (towards
  the sun; straight up for the sky), binned by their position across that direction;
  ``ray_meets`` is the exact any-hit test (intersections of slab / cylinder / sphere
  intervals).
* ``shade``: the photo from the hits (``cameras.py`` explains the cam-2 model).  Pixel
  (i, j) is the ray through the continuous pixel coordinate (u, v) = (i, j), which is the
  point that rounds to pixel (i, j) in MonoScene's projection.  The light transport (sun
  with shadow rays, sky light with occlusion, haze, supersampling) is here; what surfaces,
  sky and camera look like is ``appearance.py``.

We chose: LiDAR = Velodyne HDL-64E-like, 64 beams from +2.0 to -24.8 degrees, 1024 columns
over 360 degrees, 80 m range (rays without a return count as free space up to 80 m).
Supersampling only where the picture is discontinuous (primitive, sun / sky state or
procedural pattern changes between neighbours, ~12 % of the pixels), because textures are
filtered already: 4 more rays there cost about what 1.5 rays a pixel everywhere would.
"""
from __future__ import annotations

import math

import numpy as np

from .shapes import M_FOLIAGE

LIDAR_ROWS = 64
LIDAR_COLS = 1024
LIDAR_EL = np.deg2rad(np.linspace(2.0, -24.8, LIDAR_ROWS))     # (64,) row 0 = top beam
LIDAR_MAX_RANGE = 80.0
LIDAR_EL_STEP = float(LIDAR_EL[0] - LIDAR_EL[1])
EL0 = float(LIDAR_EL[0])

_UNIT_CUBE = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
_CUBE_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]   # 12 edges


# --------------------------------------------------------------------------- rays
def camera_rays(P2: np.ndarray, Tr: np.ndarray, width: int, height: int):
    """Rays of every pixel of a real cam-2 model, LiDAR frame.

    P2 = K [I | t] with t = K^-1 P2[:, 3]: the point X (frame of Tr) projects to K (X + t), so
    the camera centre is -t and pixel (u, v) looks along K^-1 [u, v, 1] (z component 1 in the
    frame of Tr).  Returns origin (3,), dirs (H, W, 3) float32 (not normalised) and z0, the
    camera centre's z in the frame of Tr: a hit at ray parameter s has depth z = z0 + s.
    """
    K = P2[:, :3]
    t = np.linalg.solve(K, P2[:, 3])
    Tinv = np.linalg.inv(Tr)
    origin = Tinv[:3, :3] @ (-t) + Tinv[:3, 3]
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([u, v, np.ones_like(u)], axis=-1)                    # (H, W, 3)
    d_rect = pix @ np.linalg.inv(K).T                                   # (H, W, 3), z = 1
    dirs = d_rect @ Tinv[:3, :3].T                                      # (H, W, 3) LiDAR frame
    return origin, dirs.astype(np.float32), float(-t[2])


def lidar_rays(n_cols: int = LIDAR_COLS) -> np.ndarray:
    """Unit directions (64, C, 3) of the range image; column c has azimuth -pi + (c + 0.5) 2 pi / C."""
    az = -math.pi + (np.arange(n_cols) + 0.5) * (2 * math.pi / n_cols)
    el = LIDAR_EL[:, None]
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], axis=-1)
    return d.astype(np.float32)


# --------------------------------------------------------------------------- culling
def _prim_corners(prims) -> np.ndarray:
    """(P, 8, 3) world corners of each primitive's local unit cube."""
    local = _UNIT_CUBE[None] * prims.half[:, None, :]                    # (P, 8, 3)
    return prims.centre[:, None, :] + np.einsum("pij,pkj->pki", prims.R, local)


def camera_rects(prims, P2, Tr, width, height, near=0.05) -> np.ndarray:
    """Conservative pixel rectangle (P, 4) [r0, r1, c0, c1] (half-open) of each primitive; empty
    (r0 == r1) when it lies behind the camera or outside the image.  The projection of a convex
    body is inside the convex hull of its bounding cube's projected corners; a cube that
    crosses the camera plane is clipped at depth ``near`` first."""
    return projected_rects(prims, P2 @ Tr, width, height, near)


def projected_rects(prims, M, width, height, near=0.05) -> np.ndarray:
    """``camera_rects`` for the (3, 4) projection M (LiDAR frame -> homogeneous pixels)."""
    corners = _prim_corners(prims)                                       # (P, 8, 3)
    hom = corners @ M[:, :3].T + M[:, 3]                                 # (P, 8, 3)
    w = hom[..., 2]                                                      # (P, 8) depths
    lo = np.full((len(prims), 2), np.inf)
    hi = np.full((len(prims), 2), -np.inf)
    front = (w > near).all(axis=1)                                       # wholly in front: project the corners
    uv = hom[front, :, :2] / hom[front, :, 2:3]                          # (F, 8, 2)
    lo[front], hi[front] = uv.min(axis=1), uv.max(axis=1)
    for n in np.flatnonzero(~front & (w > near).any(axis=1)):           # crossing w = near: clip the cube
        h = hom[n]
        pts = [h[k] for k in range(8) if h[k, 2] > near]
        for a, b in _CUBE_EDGES:
            wa, wb = h[a, 2], h[b, 2]
            if (wa - near) * (wb - near) < 0:
                f = (near - wa) / (wb - wa)
                pts.append(h[a] + f * (h[b] - h[a]))
        h = np.array(pts)
        uvn = h[:, :2] / h[:, 2:3]
        lo[n], hi[n] = uvn.min(axis=0), uvn.max(axis=0)
    seen = np.isfinite(lo[:, 0])                                         # behind the camera: no rectangle
    with np.errstate(invalid="ignore"):
        c0 = np.clip(np.floor(lo[:, 0]), 0, width)
        c1 = np.clip(np.ceil(hi[:, 0]) + 1, 0, width)
        r0 = np.clip(np.floor(lo[:, 1]), 0, height)
        r1 = np.clip(np.ceil(hi[:, 1]) + 1, 0, height)
    out = np.zeros((len(prims), 4), dtype=np.int64)
    ok = seen & (c1 > c0) & (r1 > r0)
    out[ok] = np.stack([r0, r1, c0, c1], axis=1)[ok].astype(np.int64)
    return out


def pixel_geometry(origin, dirs):
    """From a camera's ray grid (``camera_rays``: dirs (H, W, 3), affine in the pixel
    coordinates): d00 (3,), du (3,), dv (3,) with dirs[v, u] = d00 + u du + v dv, and the
    (3, 4) projection M (LiDAR frame -> homogeneous pixels, third row = depth)."""
    H, W, _ = dirs.shape
    if H < 2 or W < 2:
        raise ValueError(f"a camera image needs at least 2x2 pixels, got {W}x{H}")
    d = dirs.astype(np.float64)
    d00 = d[0, 0]
    du = (d[0, W - 1] - d00) / (W - 1)
    dv = (d[H - 1, 0] - d00) / (H - 1)
    Binv = np.linalg.inv(np.stack([du, dv, d00], axis=1))               # [u, v, 1] w = Binv (X - origin)
    M = np.concatenate([Binv, -(Binv @ np.asarray(origin, np.float64))[:, None]], axis=1)
    return d00, du, dv, M


def column_spans(x0, x1, y0, y1, r0, r1, n_cols: int) -> list[tuple[int, int, int, int]]:
    """Rows r0..r1 and the panoramic columns (of ``n_cols``, wrapping at +-pi) that the azimuths
    of the xy rectangle [x0, x1] x [y0, y1] (which does not hold the sensor) cover: one
    (r0, r1, c0, c1) span, or two where the rectangle straddles the wrap."""
    col_w = 2 * math.pi / n_cols
    az = [math.atan2(y, x) for x in (x0, x1) for y in (y0, y1)]
    azc = math.atan2((y0 + y1) / 2, (x0 + x1) / 2)
    rel = [(a - azc + math.pi) % (2 * math.pi) - math.pi for a in az]
    a0, a1 = azc + min(rel), azc + max(rel)
    c0 = math.floor((a0 + math.pi) / col_w - 0.5)
    c1 = math.ceil((a1 + math.pi) / col_w - 0.5) + 1
    return wrap_span(r0, r1, c0, c1, n_cols)


def wrap_span(r0: int, r1: int, c0: int, c1: int, n_cols: int) -> list[tuple[int, int, int, int]]:
    """The unwrapped panoramic columns c0..c1 (c0 < 0 or c1 > n_cols across the seam) of rows
    r0..r1 as one (r0, r1, c0, c1) rectangle, two across the seam, or every column."""
    if c1 - c0 >= n_cols:
        return [(r0, r1, 0, n_cols)]
    if c0 < 0:
        return [(r0, r1, 0, c1), (r0, r1, c0 + n_cols, n_cols)]
    if c1 > n_cols:
        return [(r0, r1, c0, n_cols), (r0, r1, 0, c1 - n_cols)]
    return [(r0, r1, c0, c1)]


def column_spans_many(x0, x1, y0, y1, n_cols: int) -> np.ndarray:
    """``column_spans`` for many xy rectangles at once (arrays (P,), numpy's ``arctan2`` for
    ``math``'s): int64 (P, 2) the unwrapped c0, c1 (``wrap_span`` makes the rectangles;
    meaningless for a rectangle that holds the sensor)."""
    col_w = 2 * math.pi / n_cols
    with np.errstate(invalid="ignore"):
        az = np.stack([np.arctan2(y0, x0), np.arctan2(y1, x0), np.arctan2(y0, x1), np.arctan2(y1, x1)])   # (4, P)
        azc = np.arctan2((y0 + y1) / 2, (x0 + x1) / 2)                               # (P,)
        rel = np.mod(az - azc + math.pi, 2 * math.pi) - math.pi                      # (4, P), Python's % sign rule
        a0, a1 = azc + rel.min(axis=0), azc + rel.max(axis=0)
        c0 = np.floor((a0 + math.pi) / col_w - 0.5)
        c1 = np.ceil((a1 + math.pi) / col_w - 0.5) + 1
    return np.stack([np.nan_to_num(c0), np.nan_to_num(c1)], axis=1).astype(np.int64)


def footprint_bounds(prims, viewpoint) -> tuple[np.ndarray, ...]:
    """The primitives' axis-aligned bounds relative to ``viewpoint`` and their footprints'
    horizontal reach: x0, y0, z0, x1, y1, z1, rmin (nearest), rmax (farthest corner), (P,)
    float64 each (the shared first half of ``lidar_rects`` and ``visibility.sensor_rects``)."""
    lo, hi = prims.aabb()                                                           # (P, 3) each
    v = np.asarray(viewpoint, np.float64)
    x0, y0, z0 = (lo - v).T                                                         # (P,) each
    x1, y1, z1 = (hi - v).T
    rmin = np.hypot(np.maximum(np.maximum(x0, 0.0), -x1), np.maximum(np.maximum(y0, 0.0), -y1))
    rmax = np.maximum(np.maximum(np.hypot(x0, y0), np.hypot(x0, y1)), np.maximum(np.hypot(x1, y0), np.hypot(x1, y1)))
    return x0, y0, z0, x1, y1, z1, rmin, rmax


def panorama_rects(x0, x1, y0, y1, r0, r1, live, above, n_cols: int) -> list[list[tuple[int, int, int, int]]]:
    """Per primitive its panoramic rectangles from its rows r0..r1 (int (P,)): none where not
    ``live``, every column where ``above`` (the sensor inside its footprint), else the
    footprint's columns (``column_spans_many``) split at the seam (``wrap_span``)."""
    spans = column_spans_many(x0, x1, y0, y1, n_cols)                               # (P, 2) c0, c1
    out: list[list[tuple[int, int, int, int]]] = [[] for _ in range(len(x0))]
    c0s, c1s = spans[:, 0].tolist(), spans[:, 1].tolist()
    r0s, r1s, ab = np.asarray(r0).tolist(), np.asarray(r1).tolist(), np.asarray(above).tolist()
    for n in np.flatnonzero(live).tolist():
        out[n] = [(r0s[n], r1s[n], 0, n_cols)] if ab[n] else wrap_span(r0s[n], r1s[n], c0s[n], c1s[n], n_cols)
    return out


def lidar_rects(prims, viewpoint, n_cols: int = LIDAR_COLS) -> list[list[tuple[int, int, int, int]]]:
    """Per primitive, the range-image rectangles [r0, r1, c0, c1] (one, or two across the
    azimuth seam) that can see it, from its world AABB: azimuths of the footprint corners,
    elevations bounded with the nearest / farthest horizontal distance (conservative).

    All primitives at once in float64 numpy; the formulas of the per-primitive loop kept in
    ``tests/test_synthetic.py`` as the reference (Python floats with ``math``), with which it is
    compared on random and street scenes: equal up to the rounding of numpy's ``hypot`` /
    ``arctan2`` against ``math``'s (conservative either way)."""
    x0, y0, z0, x1, y1, z1, rmin, rmax = footprint_bounds(prims, viewpoint)
    el_hi = np.arctan2(z1, np.where(z1 > 0, rmin, rmax))
    el_lo = np.arctan2(z0, np.where(z0 < 0, rmin, rmax))
    r0 = np.clip(np.floor((EL0 - el_hi) / LIDAR_EL_STEP), 0, LIDAR_ROWS).astype(np.int64)
    r1 = np.clip(np.ceil((EL0 - el_lo) / LIDAR_EL_STEP) + 1, 0, LIDAR_ROWS).astype(np.int64)
    live = (rmin <= LIDAR_MAX_RANGE) & (r1 > r0)
    return panorama_rects(x0, x1, y0, y1, r0, r1, live, rmin == 0.0, n_cols)    # above: the sensor in its footprint


# --------------------------------------------------------------------------- intersection
def intersect(kind: int, O: np.ndarray, D: np.ndarray, *, normals: bool = True):
    """First hit of rays O + t D (local unit coordinates; D (n, 3); O (3,), one origin for all
    rays, or (n, 3), one per ray) with the unit shape.

    Returns t (n,) (inf where missed or behind) and the local normal (n, 3) (unnormalised,
    meaningless where missed; None without ``normals``).  The ray origin is assumed outside the
    shape.  ``hit_t`` and ``local_normals`` are its two halves (the casts ask for the normals
    of the winning rays only: every operation is elementwise, so the values are the same).
    """
    t = hit_t(kind, O, D)
    return t, (local_normals(kind, O, D, t) if normals else None)


def hit_t(kind: int, O: np.ndarray, D: np.ndarray) -> np.ndarray:
    """The t (n,) of ``intersect`` (inf where missed or behind)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if kind == 0:                                                    # box: slabs
            tn, tf, _ = _slabs(O, D)
            return np.where((tn <= tf) & (tn > 0), tn, np.inf)
        if kind == 1:                                                    # cylinder, axis = local z
            return _cylinder(O, D)[0]
        if O.ndim == 1:                                                  # ellipsoid: unit sphere
            return _sphere(O, D, D @ O, float(O @ O) - 1.0)[0]
        return _sphere(O, D, (D * O).sum(axis=1), (O * O).sum(axis=1) - 1.0)[0]


def local_normals(kind: int, O: np.ndarray, D: np.ndarray, t: np.ndarray, sel=None) -> np.ndarray:
    """The local normals (k, 3) of ``intersect`` for the rays ``sel`` (bool mask or indices into
    D's rows; None: all), given ``hit_t``'s t of all the rays: computed from those rays alone,
    with the operations ``intersect`` applies to every ray, so bit for bit its rows ``sel``."""
    if sel is not None:
        D, t = D[sel], t[sel]
        if O.ndim == 2:
            O = O[sel]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if kind == 0:
            _, _, (t0, t1_, t2_) = _slabs(O, D)
            axis = np.where((t0 >= t1_) & (t0 >= t2_), 0, np.where(t1_ >= t2_, 1, 2))   # first argmax
            nrm = np.zeros_like(D)
            rows = np.arange(len(D))
            nrm[rows, axis] = -np.sign(D[rows, axis])
            return nrm
        if kind == 1:
            return _cylinder(O, D, normals=True)[1]
        return O + t[:, None] * D                                        # sphere: t is the final t


def _slabs(O, D):
    """Box slabs of rays O + t D: entry tn (n,), exit tf (n,) and the per-axis entries [t0, t1, t2]
    (each (n,)).  One axis at a time on contiguous columns (2-4x faster than on the (n, 3) array,
    the same operations on the same values); the length-3 reductions spelt out, as numpy's
    reduce over a length-3 axis is slow."""
    lo, hi = [], []
    for ax in range(3):
        inv = 1.0 / D[:, ax]
        o = O[..., ax]
        a = (-1.0 - o) * inv
        b = (1.0 - o) * inv
        lo.append(np.minimum(a, b))
        hi.append(np.maximum(a, b))
    tn = np.maximum(np.maximum(lo[0], lo[1]), lo[2])
    tf = np.minimum(np.minimum(hi[0], hi[1]), hi[2])
    return tn, tf, lo


def _cylinder(O, D, normals: bool = False):
    """Unit cylinder (axis = local z): t (n,) and, with ``normals``, the local normals (n, 3)."""
    Ox, Oy, Oz = O[..., 0], O[..., 1], O[..., 2]
    a = D[:, 0] ** 2 + D[:, 1] ** 2
    b = Ox * D[:, 0] + Oy * D[:, 1]
    c = Ox ** 2 + Oy ** 2 - 1.0
    disc = b * b - a * c
    ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    zs = Oz + ts * D[:, 2]
    side = (disc >= 0) & (a > 0) & (ts > 0) & (np.abs(zs) <= 1.0)
    t = np.where(side, ts, np.inf)
    nrm = np.stack([Ox + ts * D[:, 0], Oy + ts * D[:, 1], np.zeros_like(ts)], axis=1) if normals else None
    outside = np.abs(Oz) > 1.0                                           # origin beyond a cap plane
    if np.any(outside):
        zc = np.where(Oz > 0, 1, -1).astype(O.dtype)
        tc = (zc - Oz) / D[:, 2]
        xc = Ox + tc * D[:, 0]
        yc = Oy + tc * D[:, 1]
        cap = outside & (tc > 0) & (xc * xc + yc * yc <= 1.0) & (tc < t)
        t = np.where(cap, tc, t)
        if normals:
            nrm[cap, :2] = 0.0
            nrm[cap, 2] = np.broadcast_to(zc, t.shape)[cap]
    return t, nrm


def _sphere(O, D, b, c, normals: bool = False):
    """``intersect`` for the unit sphere, given b = D . O and c = |O|^2 - 1 (per ray or one):
    t (n,) and, with ``normals``, the local normals (n, 3)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        a = (D * D).sum(axis=1)
        disc = b * b - a * c
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        hit = (disc >= 0) & (t > 0)
        t = np.where(hit, t, np.inf)
        return t, (O + t[:, None] * D if normals else None)


def _hits_of_pairs(prims, O32, ray_parts, dir_parts, pair_prim):
    """Intersections of (primitive, rays) pairs, one batched ``intersect`` per shape kind.

    Pair i tests rays ``ray_parts[i]`` (k_i,) with local directions ``dir_parts[i]`` (k_i, 3)
    against primitive ``pair_prim[i]`` whose local ray origin is ``O32[pair_prim[i]]`` (float32).
    Returns one (ray, pair, t, kind, O, D) tuple per kind: (m,), (m,) pair index, (m,) float32,
    the kind, (m, 3) per-ray local origins and directions (``local_normals`` of the winners
    from them), the kind's pairs' rays concatenated in pair order.  Bit for bit what
    ``intersect`` gives pair by pair: every operation is elementwise, except the sphere's D . O,
    which stays one product per pair (a matrix-vector product rounds differently from an
    elementwise sum)."""
    pair_prim = np.asarray(pair_prim, np.int64)
    pair_kind = prims.kind[pair_prim]
    out = []
    for k in np.unique(pair_kind):
        pairs = np.flatnonzero(pair_kind == k)                                    # this kind's pairs, in order
        sizes = np.array([len(ray_parts[i]) for i in pairs], np.int64)
        ray = np.concatenate([ray_parts[i] for i in pairs])                       # (m,)
        D = np.concatenate([dir_parts[i] for i in pairs])                         # (m, 3) local directions
        pair = np.repeat(pairs, sizes)                                            # (m,)
        O = np.repeat(O32[pair_prim[pairs]], sizes, axis=0)                       # (m, 3) per-ray origins
        if k == 2:
            b = np.concatenate([dir_parts[i] @ O32[pair_prim[i]] for i in pairs])
            c = np.array([float(O32[p] @ O32[p]) - 1.0 for p in pair_prim[pairs]]).astype(np.float32)
            t, _ = _sphere(O, D, b, np.repeat(c, sizes))
        else:
            t = hit_t(int(k), O, D)
        out.append((ray, pair, t, int(k), O, D))
    return out


BIG_PAIR = 4096     # rays: a (primitive, rays) pair this large is tested on its own (batching it only copies)


def _nearest_hits(t, pid, nrm, prims, A, O32, rays, local, pair_prim, *, masks: bool = False,
                  big: int | None = None):
    """Update t (n,), pid (n,), nrm (n, 3) (or None) in place with the nearest hit of each ray
    over the (primitive, rays) pairs: pair i tests rays ``rays[i]`` with local directions
    ``local[i]`` against primitive ``pair_prim[i]``.  The result is that of testing the pairs
    in turn with a strict ``<`` (the nearest hit wins, the earliest pair on a tie, the value
    already in ``t``, the ground, over an equal hit), computed as: the pairs of more than
    BIG_PAIR rays in turn, the many small ones (culled screen rectangles, LiDAR column spans)
    batched per shape kind (``_hits_of_pairs``), then the lexicographic (t, pair) minimum of the
    two.  World normal = A^T n, unit, computed for each ray's final winner only.  ``masks``: also
    return each pair's hit mask (its rays).
    ``big``: the threshold (default BIG_PAIR; 0 tests every pair in turn)."""
    big = BIG_PAIR if big is None else big
    pair_prim = np.asarray(pair_prim, np.int64)
    cur = np.full(len(t), -1, np.int64)                                           # winning pair (-1: ground / none)
    seen = [None] * len(rays) if masks else None
    small = []
    won = []                                           # big pairs that took a ray: (pair, t of its rays)
    for i, n in enumerate(pair_prim):
        if len(rays[i]) <= big:
            small.append(i)
            continue
        kind = int(prims.kind[n])
        tt = hit_t(kind, O32[n], local[i])
        if masks:
            seen[i] = np.isfinite(tt)
        ray = rays[i]
        win = tt < t[ray]
        if not win.any():
            continue
        w = ray[win]
        t[w] = tt[win]
        pid[w] = n
        cur[w] = i
        won.append((i, tt))
    small_won = np.zeros(len(t), bool) if (nrm is not None and won and small) else None
    _small_pairs(t, pid, nrm, prims, A, O32, rays, local, pair_prim, small, cur, seen, small_won)
    # normals of the big pairs' final winners only (a ray a later pair takes needs none): the
    # same rows local_normals and _world_normals give for all of a pair's winners
    for i, tt in won if nrm is not None else ():
        n = pair_prim[i]
        fin = cur[rays[i]] == i
        if small_won is not None:
            fin &= ~small_won[rays[i]]
        if fin.any():
            nrm[rays[i][fin]] = _world_normals(local_normals(int(prims.kind[n]), O32[n], local[i], tt, fin), A[n])
    return seen


def _small_pairs(t, pid, nrm, prims, A, O32, rays, local, pair_prim, small, cur, seen, small_won):
    """``_nearest_hits``' small pairs (``small``: their indices), batched per shape kind, merged into
    t, pid, nrm after the big pairs (``cur``: the big pair that holds each ray, -1: none);
    ``small_won`` (n,) bool (or None) marks the rays they take."""
    masks = seen is not None
    if not small:
        return
    small = np.asarray(small, np.int64)
    hits = _hits_of_pairs(prims, O32, [rays[i] for i in small], [local[i] for i in small], pair_prim[small])
    tmin = np.full(len(t), np.inf, np.float32)
    for ray, _, tt, *_ in hits:
        np.minimum.at(tmin, ray, tt)
    best = [np.flatnonzero(tt == tmin[ray]) for ray, _, tt, *_ in hits]           # at the small pairs' minimum
    first = np.full(len(t), np.iinfo(np.int64).max)
    for (ray, pair, *_), w in zip(hits, best):
        np.minimum.at(first, ray[w], small[pair[w]])                              # its earliest pair
    for (ray, pair, tt, kind, Ok, Dk), w in zip(hits, best):
        if masks:
            starts = np.flatnonzero(np.r_[True, pair[1:] != pair[:-1]])
            for s0, s1 in zip(starts, np.r_[starts[1:], len(pair)]):
                seen[small[pair[s0]]] = np.isfinite(tt[s0:s1])
        gp = small[pair[w]]
        rw = ray[w]
        w = w[(gp == first[rw]) & ((tt[w] < t[rw]) | ((tt[w] == t[rw]) & (gp < cur[rw])))]
        rw, pw = ray[w], pair_prim[small[pair[w]]]
        t[rw] = tt[w]
        pid[rw] = pw
        if small_won is not None:
            small_won[rw] = True
        if nrm is None or not len(w):
            continue
        nl = local_normals(kind, Ok, Dk, tt, w)                                   # (len(w), 3)
        order = np.argsort(pw, kind="stable")
        bounds = np.flatnonzero(np.diff(pw[order])) + 1
        for g in np.split(order, bounds):                                         # one primitive's winners
            nrm[rw[g]] = _world_normals(nl[g], A[pw[g[0]]])


def _world_normals(nl: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Unit world normals (k, 3) A^T n of local normals nl (k, 3) of one primitive (A (3, 3))."""
    nw = nl @ A                                                                   # (k, 3) A^T n
    nw /= np.linalg.norm(nw, axis=1, keepdims=True) + 1e-12
    return nw


def cast(origin, dirs, prims, rects, ground_z: float, *, normals: bool = True, max_dist: float = 400.0,
         silhouettes: bool = False, dir_norm: np.ndarray | None = None):
    """Nearest hit of every ray of ``dirs`` (H, W, 3) from ``origin`` (3,).

    ``rects``: per primitive a list of [r0, r1, c0, c1] rectangles of rays to test.  Returns
    t (H, W) float32 ray parameter (inf: no hit), pid (H, W) int32 (primitive index, -2 ground,
    -1 none), normal (H, W, 3) float32 unit world normals (if ``normals``) and, if
    ``silhouettes``, a dict inst -> (r0, c0, bool mask) of every instance's unoccluded pixels.
    ``dir_norm`` (H, W): ``np.linalg.norm(dirs, axis=-1)``, for callers that cast the same
    directions from many origins (None: computed here).
    """
    H, W, _ = dirs.shape
    o = np.asarray(origin, dtype=np.float64)
    t = _ground_t(o[2], dirs, ground_z, max_dist, dir_norm)                          # (H, W) ground plane
    pid = np.where(np.isfinite(t), -2, -1).astype(np.int32)
    nrm = np.zeros((H, W, 3), dtype=np.float32) if normals else None
    if normals:
        nrm[..., 2] = 1.0
    A = prims.A.astype(np.float32)                                                  # (P, 3, 3)
    Oloc = np.einsum("pij,pj->pi", prims.A, o[None] - prims.centre)                 # (P, 3) float64
    O32 = Oloc.astype(np.float32)
    rays, local, pair_prim, pair_rect = [], [], [], []
    flat_ids = np.arange(H * W, dtype=np.int64).reshape(H, W)                         # (H, W) ray ids
    for n in range(len(prims)):
        for (r0, r1, c0, c1) in rects[n]:
            if r1 <= r0 or c1 <= c0:
                continue
            rays.append(flat_ids[r0:r1, c0:c1].reshape(-1))                             # (h*w,) flat ids
            local.append(dirs[r0:r1, c0:c1].reshape(-1, 3) @ A[n].T)                 # (h*w, 3) local dirs
            pair_prim.append(n)
            pair_rect.append((r0, r1, c0, c1))
    sil = {}
    if not rays:
        return t, pid, nrm, sil
    seen = _nearest_hits(t.reshape(-1), pid.reshape(-1), nrm.reshape(-1, 3) if normals else None, prims, A, O32,
                         rays, local, pair_prim, masks=silhouettes)
    if silhouettes:
        for i, (n, (r0, r1, c0, c1)) in enumerate(zip(pair_prim, pair_rect)):
            if prims.inst[n] >= 0:
                _add_silhouette(sil, int(prims.inst[n]), r0, c0, seen[i].reshape(r1 - r0, c1 - c0))
    return t, pid, nrm, sil


def _add_silhouette(sil, inst, r0, c0, mask):
    if inst not in sil:
        sil[inst] = (r0, c0, mask.copy())
        return
    R0, C0, M = sil[inst]
    nr0, nc0 = min(R0, r0), min(C0, c0)
    nr1, nc1 = max(R0 + M.shape[0], r0 + mask.shape[0]), max(C0 + M.shape[1], c0 + mask.shape[1])
    out = np.zeros((nr1 - nr0, nc1 - nc0), dtype=bool)
    out[R0 - nr0:R0 - nr0 + M.shape[0], C0 - nc0:C0 - nc0 + M.shape[1]] |= M
    out[r0 - nr0:r0 - nr0 + mask.shape[0], c0 - nc0:c0 - nc0 + mask.shape[1]] |= mask
    sil[inst] = (nr0, nc0, out)


# --------------------------------------------------------------------------- rays as lists
class RayBins:
    """Rays binned by a 2D key (n, 2) on a grid of square cells: ``query`` gives the rays whose
    cell overlaps a key rectangle (a conservative superset of the rays inside it).  Keys
    outside [lo, hi] are left out (no primitive can be hit by them)."""

    def __init__(self, keys: np.ndarray, lo, hi, cell: float):
        self.lo = np.asarray(lo, np.float64)
        self.cell = float(cell)
        span = np.maximum(np.asarray(hi, np.float64) - self.lo, 0.0)
        self.ni, self.nj = (int(x) for x in np.floor(span / self.cell) + 1)
        ij = np.floor((keys - self.lo) / self.cell)                              # (n, 2)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < self.ni) & (ij[:, 1] >= 0) & (ij[:, 1] < self.nj)
        idx = np.flatnonzero(ok)
        cid = ij[ok, 0].astype(np.int64) * self.nj + ij[ok, 1].astype(np.int64)
        order = np.argsort(cid)
        self.rays = idx[order]                                                   # ray ids sorted by cell
        self.start = np.zeros(self.ni * self.nj + 1, np.int64)
        np.cumsum(np.bincount(cid, minlength=self.ni * self.nj), out=self.start[1:])
        self.table = np.zeros((self.ni + 1, self.nj + 1), np.int64)               # summed-area count of rays
        self.table[1:, 1:] = np.diff(self.start).reshape(self.ni, self.nj).cumsum(axis=0).cumsum(axis=1)

    def query(self, a0, a1, b0, b1) -> np.ndarray:
        """Rays in the cells overlapping [a0, a1] x [b0, b1] (key units)."""
        i0 = max(int(math.floor((a0 - self.lo[0]) / self.cell)), 0)
        i1 = min(int(math.floor((a1 - self.lo[0]) / self.cell)), self.ni - 1)
        j0 = max(int(math.floor((b0 - self.lo[1]) / self.cell)), 0)
        j1 = min(int(math.floor((b1 - self.lo[1]) / self.cell)), self.nj - 1)
        return self.cells(i0, i1, j0, j1)

    def cells(self, i0: int, i1: int, j0: int, j1: int) -> np.ndarray:
        """Rays in the cells i0..i1 x j0..j1 (inclusive; empty where i1 < i0 or j1 < j0)."""
        if i1 < i0 or j1 < j0:
            return np.zeros(0, np.int64)
        st, nj = self.start, self.nj
        if i0 == i1:
            return self.rays[st[i0 * nj + j0]:st[i0 * nj + j1 + 1]]
        return np.concatenate([self.rays[st[i * nj + j0]:st[i * nj + j1 + 1]] for i in range(i0, i1 + 1)])

    def cell_ranges(self, a0, a1, b0, b1):
        """``query``'s cell ranges for many rectangles at once (arrays (P,) of key bounds):
        i0, i1, j0, j1 (P,) int64 (as ``query`` computes them: floor of the same float64
        quotients) and the number of rays in each range (0 where empty)."""
        lo0, lo1, cell = float(self.lo[0]), float(self.lo[1]), self.cell
        for name, x in (("a0", a0), ("a1", a1), ("b0", b0), ("b1", b1)):
            if not np.isfinite(np.asarray(x, np.float64)).all():
                raise ValueError(f"RayBins.cell_ranges: rectangle bound {name} must be finite")
        i0 = np.maximum(np.floor((np.asarray(a0, np.float64) - lo0) / cell), 0).astype(np.int64)
        i1 = np.minimum(np.floor((np.asarray(a1, np.float64) - lo0) / cell), self.ni - 1).astype(np.int64)
        j0 = np.maximum(np.floor((np.asarray(b0, np.float64) - lo1) / cell), 0).astype(np.int64)
        j1 = np.minimum(np.floor((np.asarray(b1, np.float64) - lo1) / cell), self.nj - 1).astype(np.int64)
        ok = (i1 >= i0) & (j1 >= j0)
        a, b, c, d = (np.where(ok, x, 0) for x in (i0, i1 + 1, j0, j1 + 1))
        T = self.table
        count = np.where(ok, T[b, d] - T[a, d] - T[b, c] + T[a, c], 0)
        return i0, i1, j0, j1, count


def _ground_t(oz, dirs, ground_z: float, max_dist: float, dir_norm: np.ndarray | None = None) -> np.ndarray:
    """Ray parameter (...,) of the rays dirs (..., 3) from height oz to the ground plane z = ground_z
    (inf: upwards, or beyond max_dist); ``dir_norm`` the rays' lengths if known."""
    dz = dirs[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(dz < 0, (ground_z - oz) / dz, np.inf).astype(np.float32)
    if dir_norm is None:
        dir_norm = np.linalg.norm(dirs, axis=-1)
    elif dir_norm.shape != dz.shape:
        raise ValueError(f"dir_norm has shape {dir_norm.shape}, expected the rays' {dz.shape}")
    tg[tg * dir_norm > max_dist] = np.inf
    return tg


def cast_list(origin, dirs, prims, candidates, ground_z: float, *, max_dist: float = 400.0):
    """``cast`` for a list of n rays from one origin (3,): dirs (n, 3).  ``candidates(p)`` gives
    the rays to test against primitive p (a superset of those that can hit it).  Returns t (n,)
    float32 (inf: no hit), pid (n,) int32 (-2 ground, -1 none), normal (n, 3) float32 unit."""
    o = np.asarray(origin, dtype=np.float64)
    dirs = np.asarray(dirs, np.float32)
    n = len(dirs)
    t = _ground_t(o[2], dirs, ground_z, max_dist)
    pid = np.where(np.isfinite(t), -2, -1).astype(np.int32)
    nrm = np.zeros((n, 3), np.float32)
    nrm[:, 2] = 1.0
    A = prims.A.astype(np.float32)
    O32 = np.einsum("pij,pj->pi", prims.A, o[None] - prims.centre).astype(np.float32)   # (P, 3) local origins
    rays, local, pair_prim = [], [], []
    for p in range(len(prims)):
        cand = candidates(p)
        if len(cand):
            rays.append(cand)
            local.append(dirs[cand] @ A[p].T)                                       # (k, 3) local dirs
            pair_prim.append(p)
    # a few hundred pairs of thousands of rays: in turn (batching them measured slower)
    _nearest_hits(t, pid, nrm, prims, A, O32, rays, local, pair_prim, big=0)
    return t, pid, nrm


def ray_meets(kind: int, O: np.ndarray, D: np.ndarray) -> np.ndarray:
    """bool (k,): the ray O + t D, t > 0 (local unit coordinates; O (k, 3), one direction D (3,)
    for all rays) meets the unit shape, or starts inside it.  Each shape is an intersection of
    convex sets whose ray intervals are exact (slabs; the infinite cylinder and the cap slab;
    the sphere): the ray meets the shape where the intersection of the intervals reaches t > 0."""
    k = len(O)
    lo = np.full(k, -np.inf, O.dtype)
    hi = np.full(k, np.inf, O.dtype)

    def slab(o, d):
        nonlocal lo, hi
        if d == 0.0:
            out = np.abs(o) > 1.0
            hi = np.where(out, -np.inf, hi)
            return
        ta = (-1.0 - o) / d
        tb = (1.0 - o) / d
        lo = np.maximum(lo, np.minimum(ta, tb))
        hi = np.minimum(hi, np.maximum(ta, tb))

    def quadric(a, b, c):                         # a t^2 + 2 b t + c <= 0 with a > 0
        nonlocal lo, hi
        disc = b * b - a * c
        r = np.sqrt(np.maximum(disc, 0.0))
        lo = np.where(disc >= 0, np.maximum(lo, (-b - r) / a), np.inf)
        hi = np.where(disc >= 0, np.minimum(hi, (-b + r) / a), -np.inf)

    D = np.asarray(D, np.float64)
    if kind == 0:
        for ax in range(3):
            slab(O[:, ax], float(D[ax]))
    elif kind == 1:
        slab(O[:, 2], float(D[2]))
        a = float(D[0] ** 2 + D[1] ** 2)
        c = O[:, 0] ** 2 + O[:, 1] ** 2 - 1.0
        if a > 0:
            quadric(a, O[:, 0] * D[0] + O[:, 1] * D[1], c)
        else:                                     # parallel to the axis: inside the circle or not
            hi = np.where(c > 0, -np.inf, hi)
    else:
        quadric(float(D @ D), O @ D, (O * O).sum(axis=1) - 1.0)
    return (lo <= hi) & (hi > 0)


def occluded_towards(points: np.ndarray, direction, prims, cell: float = 0.5, ignore=None) -> np.ndarray:
    """Shadow rays: bool (n,), True where the ray points + t direction (t > 0) meets a primitive
    (any hit; the ground plane is not an occluder; ray i does not test primitive ``ignore[i]``).
    Rays are binned by their coordinates in the plane perpendicular to ``direction``; a
    primitive is tested only against the rays in its projected bounding rectangle that start
    below its top along ``direction``."""
    pts = np.asarray(points, np.float32)
    s = np.asarray(direction, np.float64)
    s = s / np.linalg.norm(s)
    n = len(pts)
    out = np.zeros(n, bool)
    if n == 0 or len(prims) == 0:
        return out
    helper = np.array([0.0, 0.0, 1.0]) if abs(s[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(s, helper)
    e1 /= np.linalg.norm(e1)
    E = np.stack([e1, np.cross(s, e1)]).astype(np.float32)               # (2, 3) plane axes
    keys = pts @ E.T                                                       # (n, 2)
    height = pts @ s.astype(np.float32)
    corners = _prim_corners(prims)                                         # (P, 8, 3)
    ck = corners @ E.T.astype(np.float64)                                  # (P, 8, 2)
    lo, hi = ck.min(axis=1), ck.max(axis=1)
    top = (corners @ s).max(axis=1)
    bins = RayBins(keys, lo.min(axis=0), hi.max(axis=0), cell)
    A64 = prims.A
    A = A64.astype(np.float32)
    C = prims.centre.astype(np.float32)
    Ds = A64 @ s                                                           # (P, 3) local directions
    order = np.argsort(-np.prod(hi - lo, axis=1), kind="stable")           # large occluders first
    i0, i1, j0, j1, count = bins.cell_ranges(lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1])   # (P,) each
    order = order[count[order] > 0]                                        # primitives with rays to test
    kinds = prims.kind.tolist()
    for p, a0, a1, b0, b1 in zip(order.tolist(), i0[order].tolist(), i1[order].tolist(), j0[order].tolist(),
                                 j1[order].tolist()):
        cand = bins.cells(a0, a1, b0, b1)                                  # = bins.query(lo[p, 0], ...)
        keep = (height[cand] < top[p]) & ~out[cand]
        if ignore is not None:
            keep &= ignore[cand] != p
        cand = cand[keep]
        if len(cand) == 0:
            continue
        Ol = (pts[cand] - C[p]) @ A[p].T                                    # (k, 3) local origins
        out[cand[ray_meets(kinds[p], Ol, Ds[p])]] = True
    return out


# --------------------------------------------------------------------------- shading
FOLIAGE_WRAP = 0.5          # foliage: the sun lights normals up to acos(-0.5) = 120 degrees from it
SUBSAMPLES = np.array([(0.125, 0.375), (0.375, -0.125), (-0.125, -0.375), (-0.375, 0.125)])   # rotated grid


def shade(scene, origin, dirs, t, pid, nrm, rng, ground_z, *, supersample: bool = True, shadows: bool = True,
          sky_occlusion: bool = True, appearance=None, info: dict | None = None) -> np.ndarray:
    """RGB uint8 (H, W, 3) photo of the cast (t, pid, nrm) of the camera rays ``dirs``.

    Appearance (albedos, textures, sun, sky, camera) is drawn from ``appearance_rng(rng)``
    (``rng`` = the frame's stream; nothing is drawn from it) unless ``appearance`` is given.
    Light: direct sun x Lambert x a shadow ray towards the sun (``shadows``), sky light by
    the normal's elevation, dimmed where the sky straight up is blocked (``sky_occlusion``,
    under cars and trees; tested only for points out of the sun, where the sky is all the
    light: in the sun it is a sixth of it or less), a little ground bounce, aerial haze.  ``supersample``: pixels on a
    primitive / ground / sky boundary, a shadow edge or a pattern edge (``_edge_pixels``) get
    four more rays (rotated-grid sub-pixel positions, jittered) and the mean of the five.
    ``info`` (optional dict) receives the supersampled share of the pixels, the seconds taken
    and the seconds of its stages (wall clock).
    """
    import time

    from .appearance import appearance_rng, develop, draw_appearance

    tm = time.perf_counter()
    H, W, _ = dirs.shape
    d00, du, dv, M = pixel_geometry(origin, dirs)
    arng = appearance_rng(rng)
    app = draw_appearance(arng, scene) if appearance is None else appearance
    pixel = math.sqrt(np.linalg.norm(du) * np.linalg.norm(dv))            # footprint per unit ray parameter
    opts = dict(shadows=shadows, sky_occlusion=sky_occlusion)
    rad, key = _radiance(scene, app, origin, dirs.reshape(-1, 3), t.reshape(-1), pid.reshape(-1),
                         nrm.reshape(-1, 3), pixel, ground_z, **opts)
    rad = rad.reshape(H, W, 3)
    stages = {"centre": time.perf_counter() - tm}
    share = 0.0
    if supersample:
        edge = _edge_pixels(pid, key.reshape(H, W))
        r, c = np.nonzero(edge)
        share = float(edge.mean())
        if len(r):
            jit = arng.uniform(-0.1, 0.1, (len(r), len(SUBSAMPLES), 2))
            u = c[:, None] + SUBSAMPLES[None, :, 0] + jit[..., 0]                # (m, 4)
            v = r[:, None] + SUBSAMPLES[None, :, 1] + jit[..., 1]
            sd = (d00 + u[..., None] * du + v[..., None] * dv).reshape(-1, 3).astype(np.float32)
            bins = RayBins(np.stack([v.reshape(-1), u.reshape(-1)], axis=1), (0.0, 0.0), (H, W), 8.0)
            rects = projected_rects(scene.prims, M, W, H)
            cand = lambda p: (bins.query(rects[p, 0] - 1, rects[p, 1] + 1, rects[p, 2] - 1, rects[p, 3] + 1)
                              if rects[p, 1] > rects[p, 0] else np.zeros(0, np.int64))
            t1 = time.perf_counter()
            st, sp, sn = cast_list(origin, sd, scene.prims, cand, ground_z)
            stages["subsample_cast"] = time.perf_counter() - t1
            # a sub-sample on the centre ray's primitive, in a pixel without a sun (sky) edge,
            # is in the sun (under open sky) as the centre is: no shadow ray needed
            key2 = key.reshape(H, W)
            ck = key2[r, c][:, None]                                                # (m, 1)
            same = sp.reshape(len(r), -1) == pid[r, c][:, None]                     # (m, 4)
            sun_known = np.where(same & ~_differs((key2 >> 1) & 1)[r, c][:, None], (ck >> 1) & 1, -1)
            sky_known = np.where(same & ~_differs(key2 & 1)[r, c][:, None], ck & 1, -1)
            sub, _ = _radiance(scene, app, origin, sd, st, sp, sn, pixel, ground_z, sun_known=sun_known.reshape(-1),
                               sky_known=sky_known.reshape(-1), **opts)
            rad[r, c] = (rad[r, c] + sub.reshape(len(r), len(SUBSAMPLES), 3).sum(axis=1)) / (1 + len(SUBSAMPLES))
            stages["subsample"] = time.perf_counter() - tm - stages["centre"]
    t1 = time.perf_counter()
    img = develop(app, rad, arng)
    stages["develop"] = time.perf_counter() - t1
    if info is not None:
        info.update(supersampled_share=share, seconds=time.perf_counter() - tm, stages=stages)
    return img


def _differs(x: np.ndarray) -> np.ndarray:
    """bool (H, W): x differs from one of the pixel's 4-neighbours."""
    edge = np.zeros(x.shape, bool)
    step = x[1:] != x[:-1]
    edge[1:] |= step
    edge[:-1] |= step
    step = x[:, 1:] != x[:, :-1]
    edge[:, 1:] |= step
    edge[:, :-1] |= step
    return edge


def _edge_pixels(pid: np.ndarray, key: np.ndarray) -> np.ndarray:
    """bool (H, W): pixels with a 4-neighbour of another primitive / ground / sky (``pid``) or
    another light / pattern state (``key``: in the sun or not, sky blocked or not, lane
    marking, paving joint, window, glass...): where the picture is discontinuous.  Textures
    are band-limited already and need no extra rays."""
    return _differs(pid) | _differs(key)


def _radiance(scene, app, origin, d, t, pid, nrm, pixel, ground_z, *, shadows, sky_occlusion, sun_known=None,
              sky_known=None):
    """Linear radiance (n, 3) of the rays d (n, 3) with their cast t, pid, nrm (n,), (n,), (n, 3),
    and the light / pattern state (n,) int32: pattern id * 4 + 2 (in the sun) + 1 (sky open).
    ``sun_known`` / ``sky_known`` (n,) int: 1 / 0 where the ray's point is known to be in the
    sun / not (under open sky / not), -1 (or None) where a shadow ray must tell."""
    from .appearance import GROUND_CLASSES, ground_albedo, prim_albedo, sky_radiance

    prims = scene.prims
    out = np.empty((len(d), 3), np.float32)
    state = np.zeros(len(d), np.int32)
    hit = np.isfinite(t)
    if (~hit).any():
        out[~hit] = sky_radiance(app, d[~hit])
    if not hit.any():
        return out, state
    dh, th, ph, nh = d[hit], t[hit], pid[hit], nrm[hit]
    P = np.asarray(origin, np.float32) + th[:, None] * dh                           # (k, 3) hit points
    dlen = np.sqrt(np.einsum("ij,ij->i", dh, dh))
    cosv = np.abs(np.einsum("ij,ij->i", nh, dh)) / dlen
    fp = (th * pixel / np.sqrt(np.maximum(cosv, 0.02))).astype(np.float32)          # metres per pixel
    alb = np.empty((len(th), 3), np.float32)
    leaf = np.ones(len(th), np.float32)                                              # leaves shading leaves
    pat = np.zeros(len(th), np.int32)
    g = ph == -2
    if g.any():
        alb[g], pat[g] = ground_albedo(app, scene.road, P[g], fp[g])
    pc = np.where(ph >= 0, prims.cls[np.maximum(ph, 0)], 0)
    slab = (ph >= 0) & np.isin(pc, GROUND_CLASSES) & (prims.inst[np.maximum(ph, 0)] < 0) & (nh[:, 2] > 0.7)
    if slab.any():                                   # the top of the raised ground (slab primitives)
        alb[slab], pat[slab] = ground_albedo(app, scene.road, P[slab], fp[slab], gcls=pc[slab])
    o = (ph >= 0) & ~slab
    if o.any():
        alb[o], leaf[o], pat[o] = prim_albedo(app, prims, ph[o], P[o], nh[o], fp[o], ground_z)
    sun = app.sun.astype(np.float32)
    cos_sun = nh @ sun
    lam = np.clip(cos_sun, 0.0, 1.0)
    fol = np.zeros(len(th), bool)
    fol[o] = prims.mat[ph[o]] == M_FOLIAGE
    # foliage: light wraps around (leaves face every way and let light through), and a crown
    # does not shadow itself
    lam[fol] = np.clip((cos_sun[fol] + FOLIAGE_WRAP) / (1 + FOLIAGE_WRAP), 0.0, 1.0)
    lift = P + nh * (0.01 + 2e-4 * th[:, None])                                    # shadow-ray origins
    if shadows:
        sk = np.full(len(th), -1) if sun_known is None else sun_known[hit]
        lam[sk == 0] = 0.0
        lit = np.flatnonzero((lam > 0) & (sk < 0))
        ign = np.where(fol[lit], ph[lit], -1)
        lam[lit[occluded_towards(lift[lit], app.sun, prims, ignore=ign)]] = 0.0
    skyv = np.where(fol, 0.6 + 0.4 * nh[:, 2], 0.5 + 0.5 * nh[:, 2])
    open_sky = np.ones(len(th), bool)
    if sky_occlusion:
        kk = np.full(len(th), -1) if sky_known is None else sky_known[hit]
        open_sky = kk != 0
        ask = np.flatnonzero((kk < 0) & (lam == 0))          # in the sun the sky light is a small part
        open_sky[ask] = ~occluded_towards(lift[ask], (0.0, 0.0, 1.0), prims, ignore=np.where(fol[ask], ph[ask], -1))
        skyv = np.where(open_sky, skyv, skyv * app.sky_occlusion)
    state[hit] = pat * 4 + 2 * (lam > 0) + open_sky
    lam *= leaf
    skyv *= 0.5 + 0.5 * leaf
    E = (lam[:, None] * app.sun_rgb[None].astype(np.float32) + skyv[:, None] * app.sky_rgb[None].astype(np.float32)
         + (0.5 - 0.5 * nh[:, 2:3]) * app.bounce_rgb[None].astype(np.float32))
    L = alb * E
    f = np.exp(-th * dlen / app.haze)[:, None].astype(np.float32)
    out[hit] = L * f + (0.9 * app.horizon[None]).astype(np.float32) * (1 - f)
    return out, state
