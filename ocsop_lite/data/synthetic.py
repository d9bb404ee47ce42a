"""The synthetic street world: procedural scenes in the SemanticKITTI volume (issue 3).

Nobody can download SemanticKITTI here, so the project ships its own data: street scenes built
from analytic primitives, rendered through the real KITTI cam-2 model and written in the real
SemanticKITTI / KITTI-object formats (``commands/make_data.py``). This file holds the *scene
model* (cameras, road layout, the shapes of every class, placement); ``synthetic_render.py``
holds the ray caster, the voxeliser and the visibility masks; ``generate_frame`` below ties
them together.

The paper says (Sec. IV-A): SemanticKITTI, 256x256x32 voxels of 0.2 m, cam-2 images cropped
to 1220x370, 19 semantic classes + empty + unknown; the detection branch is trained on KITTI
object boxes (Car, Pedestrian, Cyclist).  It says nothing about synthetic data: all of the
world below is our choice.

Conventions
  * LiDAR frame of the current pose: x forward, y left, z up, metres; the SSC volume is
    x 0..51.2, y -25.6..25.6, z -2..4.4.  The ground is the plane z = ``GROUND_Z`` = -1.81
    (the LiDAR sits 1.81 m above the road; real KITTI: 1.73 m).  We chose 1 cm below a voxel
    boundary so that the ground's surface voxels are exactly the bottom layer k = 0 and every
    object standing on the ground starts in layer k = 1 (no voxel is shared between the road
    surface and a car's wheel, which keeps "voxels inside a box have that box's class" exact).
  * Cameras: the real calibrations (P0..P3, Tr) of odometry sequences 00 (1241x376),
    03 (1242x375), 08 (1226x370) and of two KITTI-object frames (R0_rect folded into Tr,
    1224x370 and 1242x375) are constants below; sequence S renders with ``SEQUENCE_CAMERA[S]``
    (00-02 -> seq 00, 03 -> seq 03, 04-08 -> seq 08, as in real KITTI; 09, 10 -> the object
    frames, for variety).  The renderer uses the *full* P2, i.e. true cam-2 geometry with its
    baseline term P2[:, 3]: a pixel (u, v) is the ray  X(s) = -t + s K^-1 [u, v, 1]  in the
    frame of Tr (rect cam-0), t = K^-1 P2[:, 3].  Real KITTI behaves the same way, and
    MonoScene's K = P2[:3, :3], T = Tr projection (``geometry.py``) is a ~6 cm approximation of
    it, exactly as on real data.  The stored depth is z in the frame of Tr (the camera frame
    the lifting uses), not the distance along the ray.
  * Pixel (i, j) is the ray through the continuous pixel coordinate (u, v) = (i, j), which is
    the point that rounds to pixel (i, j) in MonoScene's projection.
  * Classes: learning ids of ``classes.py``; files hold raw ids (``classes.to_raw``).
  * Boxes: LiDAR boxes (N, 7) [x, y, z, l, w, h, yaw] (``geometry.py``), tight around the
    object's primitives (riders included).  KITTI types: car -> Car, person -> Pedestrian,
    bicyclist and motorcyclist -> Cyclist (KITTI has no motorcyclist type; riders on two
    wheels are its Cyclists), truck -> Truck, other-vehicle -> Tram (buses, trams), parked
    bicycle / motorcycle -> Misc.

We chose, and why
  * Shapes are unions of three unit primitives (box, cylinder, ellipsoid) under an affine map,
    so one ray/primitive intersection routine and one membership test serve the image, the
    LiDAR scans and the voxels: what the image shows at a pixel is what the voxels hold there.
  * Objects are deliberately more frequent than in real KITTI (several cars and some people
    per frame in view) so that a CPU-sized training run sees enough of them; docs/data.md
    compares the class frequencies with SemanticKITTI's.  They are not easy: parked in rows
    with 0.3-1.2 m gaps, behind each other, truncated by the image border, colours and sizes
    varied per object (KITTI size statistics with their spread).
  * One ``numpy.random.Generator(PCG64(SeedSequence([seed, frame])))`` per frame: frames are
    independent, so parallel workers write byte-identical files.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..config import FULL_DIMS, FULL_VOXEL_SIZE, VOXEL_ORIGIN

GROUND_Z = -1.81             # metres, LiDAR frame (see the docstring)

# learning ids used below (classes.CLASS_NAMES)
CAR, BICYCLE, MOTORCYCLE, TRUCK, OTHER_VEHICLE, PERSON, BICYCLIST, MOTORCYCLIST = range(1, 9)
ROAD, PARKING, SIDEWALK, OTHER_GROUND, BUILDING, FENCE, VEGETATION, TRUNK, TERRAIN, POLE, SIGN = range(9, 20)

KITTI_TYPE = {CAR: "Car", PERSON: "Pedestrian", BICYCLIST: "Cyclist", MOTORCYCLIST: "Cyclist",
              TRUCK: "Truck", OTHER_VEHICLE: "Tram", BICYCLE: "Misc", MOTORCYCLE: "Misc"}

BOX, CYLINDER, ELLIPSOID = 0, 1, 2
# materials (shading variants in synthetic_render.shade)
M_PLAIN, M_FACADE, M_CABIN, M_FOLIAGE, M_TYRE, M_SKIN = range(6)

# --------------------------------------------------------------------------- real cameras
# Numbers copied from real KITTI calibration files (odometry calib.txt of sequences 00, 03, 08
# and KITTI-object calib/000000, 000001).  Image sizes are those of the real sequences.
_P = {
    "00": (718.856, 607.1928, 185.2157, 45.38225, -0.1130887, 0.003779761,
           -386.1448, 0.0, 0.0, -337.2877, 2.369057, 0.004915215),
    "03": (721.5377, 609.5593, 172.854, 44.85728, 0.2163791, 0.002745884,
           -387.5744, 0.0, 0.0, -339.5242, 2.199936, 0.002729905),
    "08": (707.0912, 601.8873, 183.1104, 46.88783, 0.1178601, 0.006203223,
           -379.8145, 0.0, 0.0, -333.4597, 1.93013, 0.003318498),
    "obj0": (707.0493, 604.0814, 180.5066, 45.75831, -0.3454157, 0.004981016,
             -379.7842, 0.0, 0.0, -334.1081, 2.33066, 0.003201153),
    "obj1": (721.5377, 609.5593, 172.854, 44.85728, 0.2163791, 0.002745884,
             -387.5744, 0.0, 0.0, -339.5242, 2.199936, 0.002729905),
}
_TR = {
    "00": (4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02,
           -7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02,
           9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01),
    "03": (2.347736981471e-04, -9.999441545438e-01, -1.056347781105e-02, -2.796816941295e-03,
           1.044940741659e-02, 1.056535364138e-02, -9.998895741176e-01, -7.510879138296e-02,
           9.999453885620e-01, 1.243653783865e-04, 1.045130299567e-02, -2.721327964059e-01),
    "08": (-1.857739385241e-03, -9.999659513510e-01, -8.039975204516e-03, -4.784029760483e-03,
           -6.481465826011e-03, 8.051860151134e-03, -9.999466081774e-01, -7.337429464231e-02,
           9.999773098287e-01, -1.805528627661e-03, -6.496203536139e-03, -3.339968064433e-01),
}
# KITTI-object frames: R0_rect and Tr_velo_to_cam; the synthetic world folds R0_rect into Tr.
_OBJ_R0 = {
    "obj0": (9.999128e-01, 1.009263e-02, -8.511932e-03, -1.012729e-02, 9.999406e-01, -4.037671e-03,
             8.470675e-03, 4.123522e-03, 9.999556e-01),
    "obj1": (9.999239e-01, 9.837760e-03, -7.445048e-03, -9.869795e-03, 9.999421e-01, -4.278459e-03,
             7.402527e-03, 4.351614e-03, 9.999631e-01),
}
_OBJ_TR = {
    "obj0": (6.927964e-03, -9.999722e-01, -2.757829e-03, -2.457729e-02, -1.162982e-03, 2.749836e-03,
             -9.999955e-01, -6.127237e-02, 9.999753e-01, 6.931141e-03, -1.143899e-03, -3.321029e-01),
    "obj1": (7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03, 1.480249e-02, 7.280733e-04,
             -9.998902e-01, -7.631618e-02, 9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01),
}
TR_IMU_TO_VELO = np.array([
    [9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01],
    [-7.854027e-04, 9.998898e-01, -1.482298e-02, 3.195559e-01],
    [2.024406e-03, 1.482454e-02, 9.998881e-01, -7.997231e-01],
    [0.0, 0.0, 0.0, 1.0]])
_SIZES = {"00": (1241, 376), "03": (1242, 375), "08": (1226, 370), "obj0": (1224, 370), "obj1": (1242, 375)}
SEQUENCE_CAMERA = {"00": "00", "01": "00", "02": "00", "03": "03", "04": "08", "05": "08",
                   "06": "08", "07": "08", "08": "08", "09": "obj0", "10": "obj1"}


@dataclass(frozen=True)
class Camera:
    """A real KITTI cam-2 calibration. ``P`` are the four 3x4 projections (rect cam-0 frame),
    ``Tr`` (4, 4) maps LiDAR -> that frame, ``size`` = (W, H) of the raw image."""
    name: str
    P: tuple                 # (P0, P1, P2, P3), each (3, 4) float64
    Tr: np.ndarray           # (4, 4)
    size: tuple[int, int]

    @property
    def P2(self) -> np.ndarray:
        return self.P[2]

    def calib_txt(self) -> dict:
        """For ``semantic_kitti.write_calib``."""
        return {"P0": self.P[0], "P1": self.P[1], "P2": self.P[2], "P3": self.P[3], "Tr": self.Tr}

    def object_calib(self) -> dict:
        """For ``kitti_object.write_object_calib``: R0_rect = I, Tr_velo_to_cam = Tr."""
        return {"P0": self.P[0], "P1": self.P[1], "P2": self.P[2], "P3": self.P[3],
                "R0_rect": np.eye(3), "Tr_velo_to_cam": self.Tr, "Tr_imu_to_velo": TR_IMU_TO_VELO}


def _camera(name: str) -> Camera:
    f, cx, cy, p03, p13, p23, p1_03, _, _, p3_03, p3_13, p3_23 = _P[name]

    def proj(tx, ty, tz):
        return np.array([[f, 0.0, cx, tx], [0.0, f, cy, ty], [0.0, 0.0, 1.0, tz]])

    P = (proj(0.0, 0.0, 0.0), proj(p1_03, 0.0, 0.0), proj(p03, p13, p23), proj(p3_03, p3_13, p3_23))
    if name in _TR:
        Tr = geometry.as_homogeneous(np.array(_TR[name]).reshape(3, 4))
    else:
        Tr = geometry.rect_from_velo(np.array(_OBJ_R0[name]).reshape(3, 3),
                                     np.array(_OBJ_TR[name]).reshape(3, 4))
    return Camera(name, P, Tr, _SIZES[name])


CAMERAS = {k: _camera(k) for k in _P}


def camera_for_sequence(sequence: str) -> Camera:
    if sequence not in SEQUENCE_CAMERA:
        raise ValueError(f"no camera for sequence {sequence!r}; expected one of {sorted(SEQUENCE_CAMERA)}")
    return CAMERAS[SEQUENCE_CAMERA[sequence]]


# --------------------------------------------------------------------------- primitives
@dataclass
class Prims:
    """Struct of arrays, one row per primitive. A point p is inside primitive n when its local
    coordinates q = A_n (p - c_n) satisfy the unit shape of ``kind``: box max|q| <= 1,
    cylinder q_x^2 + q_y^2 <= 1 and |q_z| <= 1 (axis = local z), ellipsoid |q| <= 1."""
    kind: np.ndarray         # (P,) int   BOX / CYLINDER / ELLIPSOID
    centre: np.ndarray       # (P, 3)
    R: np.ndarray            # (P, 3, 3) local -> world rotation (columns = local axes)
    half: np.ndarray         # (P, 3) half extents / radii along the local axes
    cls: np.ndarray          # (P,) learning id
    inst: np.ndarray         # (P,) object index, -1 for the static world
    colour: np.ndarray       # (P, 3) RGB in [0, 1]
    mat: np.ndarray          # (P,) material
    tex: np.ndarray          # (P, 3) texture scale (1/m), texture amplitude, texture offset

    @property
    def A(self) -> np.ndarray:
        """(P, 3, 3) world -> local unit coordinates: diag(1/half) R^T."""
        return np.transpose(self.R, (0, 2, 1)) / self.half[:, :, None]

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounds (P, 3) lo, hi (of the local unit cube, so conservative)."""
        ext = np.einsum("pij,pj->pi", np.abs(self.R), self.half)
        return self.centre - ext, self.centre + ext

    def __len__(self) -> int:
        return len(self.kind)


class PrimList:
    """Collects primitives while a scene is built; ``finish()`` gives ``Prims``."""

    def __init__(self):
        self.rows = []

    def add(self, kind, centre, half, cls, colour, *, yaw=0.0, R=None, inst=-1, mat=M_PLAIN,
            tex=(1.0, 0.15, 0.0)):
        if R is None:
            R = rot_z(yaw)
        half = np.maximum(np.asarray(half, dtype=np.float64), 1e-3)
        self.rows.append((kind, np.asarray(centre, np.float64), np.asarray(R, np.float64), half, cls,
                          inst, np.clip(np.asarray(colour, np.float64), 0, 1), mat, tex))

    def finish(self) -> Prims:
        if not self.rows:
            raise ValueError("scene has no primitives")
        cols = list(zip(*self.rows))
        return Prims(kind=np.array(cols[0], np.int64), centre=np.stack(cols[1]), R=np.stack(cols[2]),
                     half=np.stack(cols[3]), cls=np.array(cols[4], np.int64), inst=np.array(cols[5], np.int64),
                     colour=np.stack(cols[6]), mat=np.array(cols[7], np.int64),
                     tex=np.array(cols[8], np.float64))


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


# --------------------------------------------------------------------------- road model
@dataclass
class Road:
    """The street in curvilinear coordinates (s along the ego lane's centre curve, d to its left).

    The ego lane's centre passes through the LiDAR origin with heading ``heading`` and constant
    curvature ``kappa`` (0 = straight).  The carriageway spans d in [d0, d1]; parking strips,
    sidewalks and the verge follow on each side; a perpendicular cross road (a junction) may
    cross at s = ``junction_s``.
    """
    kappa: float
    heading: float
    lane_w: float
    d0: float                                  # right edge of the carriageway (d < 0)
    d1: float                                  # left edge
    park: tuple[float, float]                  # parking-strip width right, left (0 = none)
    walk: tuple[float, float]                  # sidewalk width right, left
    verge: tuple[int, int]                     # ground class beyond the sidewalk, right, left
    junction_s: float | None
    junction_w: float
    patches: list = field(default_factory=list)   # (s0, s1, dlo, dhi, class) ground areas beyond the sidewalk

    # ----- curve
    def point(self, s, d=0.0) -> np.ndarray:
        """World (x, y) of curvilinear (s, d); arrays broadcast -> (..., 2)."""
        s = np.asarray(s, dtype=np.float64)
        d = np.asarray(d, dtype=np.float64)
        th = self.heading + self.kappa * s
        if abs(self.kappa) < 1e-6:
            x = s * math.cos(self.heading)
            y = s * math.sin(self.heading)
        else:
            x = (np.sin(th) - math.sin(self.heading)) / self.kappa
            y = (math.cos(self.heading) - np.cos(th)) / self.kappa
        return np.stack([x - d * np.sin(th), y + d * np.cos(th)], axis=-1)

    def tangent_angle(self, s) -> np.ndarray:
        return self.heading + self.kappa * np.asarray(s, dtype=np.float64)

    def to_sd(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of ``point``: world (x, y) -> (s, d)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        c, sn = math.cos(self.heading), math.sin(self.heading)
        if abs(self.kappa) < 1e-6:
            return x * c + y * sn, -x * sn + y * c
        R = 1.0 / self.kappa
        cx, cy = -R * sn, R * c                       # centre of curvature
        px, py = x - cx, y - cy
        ox, oy = -cx, -cy                             # origin relative to the centre
        alpha = np.arctan2(ox * py - oy * px, ox * px + oy * py)
        return R * alpha, R - math.copysign(1.0, R) * np.hypot(px, py)

    # ----- cross-section
    def side_edges(self):
        """Per side (right, left): (sign, d of the carriageway edge)."""
        return ((-1.0, self.d0), (1.0, self.d1))

    def ground_class(self, x, y) -> np.ndarray:
        """Learning id of the ground at world (x, y), any shape."""
        s, d = self.to_sd(x, y)
        out = np.empty(np.shape(s), dtype=np.uint8)
        out[...] = self.verge[0]
        out[d > 0] = self.verge[1]
        for side, (sign, edge) in enumerate(self.side_edges()):
            e = sign * (d - edge)                     # distance beyond the carriageway edge
            pw, ww = self.park[side], self.walk[side]
            out[(e > 0) & (e <= pw)] = PARKING
            out[(e > pw) & (e <= pw + ww)] = SIDEWALK
        for s0, s1, dlo, dhi, cls in self.patches:
            out[(s >= s0) & (s <= s1) & (d >= dlo) & (d <= dhi)] = cls
        out[(d >= self.d0) & (d <= self.d1)] = ROAD
        if self.junction_s is not None:
            a = np.abs(s - self.junction_s)
            hw = self.junction_w / 2
            ww = max(self.walk)
            out[(a <= hw + ww) & (a > hw) & ((d < self.d0 - self.park[0]) | (d > self.d1 + self.park[1]))] = SIDEWALK
            out[a <= hw] = ROAD
        return out

    def marking(self, x, y) -> np.ndarray:
        """bool: white lane markings (dashed lane lines, solid edge lines) at world (x, y)."""
        s, d = self.to_sd(x, y)
        m = np.zeros(np.shape(s), dtype=bool)
        n_lanes = int(round((self.d1 - self.d0) / self.lane_w))
        for k in range(1, n_lanes):
            dash = np.mod(s, 9.0) < 3.0
            m |= (np.abs(d - (self.d0 + k * self.lane_w)) < 0.07) & dash
        m |= (np.abs(d - self.d0 - 0.25) < 0.06) | (np.abs(d - self.d1 + 0.25) < 0.06)
        if self.junction_s is not None:
            m &= np.abs(s - self.junction_s) > self.junction_w / 2
        return m

    def in_junction(self, s, margin=0.0) -> bool:
        return self.junction_s is not None and abs(s - self.junction_s) < self.junction_w / 2 + max(self.walk) + margin


# --------------------------------------------------------------------------- object shapes
# KITTI label statistics (mean, std) of (l, w, h), metres; the synthetic classes without a
# KITTI type use typical catalogue sizes.
SIZE_STATS = {
    CAR: ((3.88, 0.43), (1.63, 0.10), (1.53, 0.14)),
    TRUCK: ((10.1, 2.0), (2.59, 0.15), (3.25, 0.30)),
    OTHER_VEHICLE: ((11.5, 1.2), (2.55, 0.08), (3.05, 0.12)),     # buses / trams
    PERSON: ((0.84, 0.23), (0.66, 0.14), (1.76, 0.11)),
    BICYCLIST: ((1.76, 0.18), (0.60, 0.12), (1.74, 0.09)),
    MOTORCYCLIST: ((2.10, 0.15), (0.85, 0.08), (1.60, 0.08)),
    BICYCLE: ((1.70, 0.10), (0.55, 0.05), (1.05, 0.05)),
    MOTORCYCLE: ((2.05, 0.15), (0.80, 0.06), (1.25, 0.08)),
}
SIZE_LIMITS = {CAR: (3.2, 5.0), TRUCK: (6.5, 14.0), OTHER_VEHICLE: (9.0, 14.0)}

CAR_PAINTS = np.array([(0.85, 0.85, 0.86), (0.62, 0.63, 0.65), (0.12, 0.12, 0.13), (0.55, 0.08, 0.07),
                       (0.10, 0.20, 0.45), (0.35, 0.36, 0.38), (0.12, 0.28, 0.18), (0.80, 0.65, 0.20),
                       (0.25, 0.30, 0.55), (0.90, 0.90, 0.80)])
CLOTHES = np.array([(0.10, 0.12, 0.25), (0.20, 0.20, 0.22), (0.55, 0.10, 0.10), (0.80, 0.78, 0.70),
                    (0.15, 0.35, 0.20), (0.45, 0.30, 0.15), (0.85, 0.55, 0.10), (0.30, 0.45, 0.70)])
SKIN = np.array([(0.90, 0.72, 0.60), (0.75, 0.55, 0.42), (0.45, 0.30, 0.22)])


def sample_size(rng, cls) -> np.ndarray:
    """(l, w, h) from the class statistics, clipped to +-2 std (and catalogue limits)."""
    out = np.array([m + s * float(np.clip(rng.standard_normal(), -2, 2)) for m, s in SIZE_STATS[cls]])
    if cls in SIZE_LIMITS:
        out[0] = np.clip(out[0], *SIZE_LIMITS[cls])
    if cls in (PERSON,):
        out[:2] = np.maximum(out[:2], (0.45, 0.40))
    return out


def _jitter(rng, colour, amount=0.06):
    return np.clip(np.asarray(colour) + rng.uniform(-amount, amount, 3), 0, 1)


class ObjectBuilder:
    """Adds the non-box shape of one object in its box frame (x along the heading, y left,
    z up from the box bottom) to a ``PrimList``; every part lies inside the l x w x h box."""

    def __init__(self, prims: PrimList, rng, centre_xy, bottom_z, yaw, lwh, cls, inst):
        self.p, self.rng, self.yaw, self.cls, self.inst = prims, rng, yaw, cls, inst
        self.c = np.array([centre_xy[0], centre_xy[1], bottom_z])
        self.Ryaw = rot_z(yaw)
        self.l, self.w, self.h = lwh

    def part(self, kind, xyz, half, colour, R_local=None, mat=M_PLAIN, cls=None, tex=(2.0, 0.10, 0.0)):
        R = self.Ryaw if R_local is None else self.Ryaw @ R_local
        self.p.add(kind, self.c + self.Ryaw @ np.asarray(xyz, np.float64), half, self.cls if cls is None else cls,
                   colour, R=R, inst=self.inst, mat=mat, tex=(tex[0], tex[1], self.rng.uniform(0, 100)))

    def wheel(self, x, y, r, half_w, colour=(0.06, 0.06, 0.07)):
        # cylinder axis along the box's y (local z -> y: rotate about x by 90 degrees)
        self.part(CYLINDER, (x, y, r), (r, r, half_w), colour, R_local=rot_x(math.pi / 2), mat=M_TYRE)

    # ----- vehicles
    def car(self):
        l, w, h, rng = self.l, self.w, self.h, self.rng
        paint = _jitter(rng, CAR_PAINTS[rng.integers(len(CAR_PAINTS))], 0.04)
        r = float(np.clip(0.21 * h, 0.28, 0.36))
        clear = 0.16 * h
        body_top = rng.uniform(0.55, 0.62) * h
        self.part(BOX, (0, 0, (clear + body_top) / 2), (l / 2, w / 2 - 0.01, (body_top - clear) / 2), paint,
                  tex=(3.0, 0.05, 0))
        cab_l = rng.uniform(0.45, 0.58) * l
        cab_x = rng.uniform(-0.12, 0.0) * l
        self.part(BOX, (cab_x, 0, (body_top + h) / 2), (cab_l / 2, 0.44 * w, (h - body_top) / 2), paint,
                  mat=M_CABIN)
        for sx in (-1, 1):
            for sy in (-1, 1):
                self.wheel(sx * (l / 2 - r - 0.25 * r), sy * (w / 2 - 0.11), r, 0.1)

    def truck(self):
        l, w, h, rng = self.l, self.w, self.h, self.rng
        cab_l = rng.uniform(1.8, 2.3)
        cab_col = _jitter(rng, CAR_PAINTS[rng.integers(len(CAR_PAINTS))], 0.05)
        box_col = _jitter(rng, (0.85, 0.85, 0.83), 0.1)
        r = 0.48
        self.part(BOX, (l / 2 - cab_l / 2, 0, 0.45 + (0.82 * h - 0.45) / 2),
                  (cab_l / 2, w / 2 - 0.03, (0.82 * h - 0.45) / 2), cab_col, mat=M_CABIN)
        cargo_l = l - cab_l - 0.25
        self.part(BOX, (-l / 2 + cargo_l / 2, 0, 1.05 + (h - 1.05) / 2), (cargo_l / 2, w / 2, (h - 1.05) / 2), box_col,
                  tex=(1.0, 0.08, 0))
        self.part(BOX, (-l / 2 + cargo_l / 2 + 0.3, 0, 0.75), (cargo_l / 2 - 0.3, w / 2 - 0.25, 0.28),
                  (0.15, 0.15, 0.15))
        xs = [l / 2 - cab_l / 2, -l / 2 + 1.1, -l / 2 + 2.2]
        for x in xs:
            for sy in (-1, 1):
                self.wheel(x, sy * (w / 2 - 0.2), r, 0.17)

    def bus(self):
        l, w, h, rng = self.l, self.w, self.h, self.rng
        col = _jitter(rng, [(0.9, 0.8, 0.2), (0.85, 0.15, 0.1), (0.9, 0.9, 0.9), (0.2, 0.45, 0.8)][rng.integers(4)], 0.05)
        r = 0.5
        self.part(BOX, (0, 0, 0.35 + (h - 0.35) / 2), (l / 2, w / 2, (h - 0.35) / 2), col, mat=M_CABIN)
        for x in (l / 2 - 2.5, -l / 2 + 2.8):
            for sy in (-1, 1):
                self.wheel(x, sy * (w / 2 - 0.25), r, 0.18)

    # ----- two-wheelers and people
    def bicycle_frame(self, l, colour, motor=False):
        """Two wheels + frame (+ engine block for a motorcycle) along the box's x axis."""
        r = 0.3 if motor else 0.34
        hw = 0.07 if motor else 0.03
        wb = l - 2 * r
        for x in (-wb / 2, wb / 2):
            self.wheel(x, 0.0, r, hw)
        if motor:
            self.part(BOX, (0.0, 0, r + 0.15), (wb / 2 * 0.8, 0.2, 0.22), colour)           # engine + tank
            self.part(BOX, (-wb / 4, 0, r + 0.42), (wb / 4, 0.14, 0.06), (0.08, 0.08, 0.08))  # seat
            self.part(CYLINDER, (wb / 2 - 0.05, 0, r + 0.45), (0.03, 0.03, 0.33), (0.2, 0.2, 0.2),
                      R_local=rot_x(math.pi / 2))                                            # handlebar
        else:
            a = math.atan2(0.35, wb * 0.55)
            self.part(BOX, (0.0, 0, r + 0.2), (wb * 0.33, 0.025, 0.025), colour, R_local=rot_y(-a))   # down tube
            self.part(BOX, (0.0, 0, r + 0.36), (wb * 0.3, 0.025, 0.025), colour)                      # top tube
            self.part(BOX, (-wb * 0.22, 0, r + 0.5), (0.12, 0.07, 0.03), (0.08, 0.08, 0.08))           # saddle
            self.part(CYLINDER, (wb * 0.36, 0, r + 0.5), (0.025, 0.025, 0.26), (0.25, 0.25, 0.25),
                      R_local=rot_x(math.pi / 2))                                                      # handlebar

    def person_parts(self, x0, z_feet, height, width, depth, riding=False, helmet=False):
        rng = self.rng
        shirt = _jitter(rng, CLOTHES[rng.integers(len(CLOTHES))], 0.05)
        trousers = _jitter(rng, CLOTHES[rng.integers(len(CLOTHES))], 0.05)
        skin = SKIN[rng.integers(len(SKIN))]
        head_r = 0.11 * height / 1.75
        leg_h = 0.47 * height
        torso_h = height - leg_h - 2 * head_r - 0.04
        hw = width / 2
        if riding:           # legs bent towards the pedals, torso leaning forward
            for sy in (-1, 1):
                self.part(CYLINDER, (x0 + 0.12, sy * 0.12, z_feet + leg_h * 0.5), (0.065, 0.065, leg_h * 0.45),
                          trousers, R_local=rot_y(0.45))
            lean = 0.35
            self.part(BOX, (x0 + 0.05, 0, z_feet + leg_h + torso_h / 2), (0.13, min(hw, 0.2), torso_h / 2), shirt,
                      R_local=rot_y(lean))
            for sy in (-1, 1):
                self.part(CYLINDER, (x0 + 0.28, sy * min(hw, 0.22), z_feet + leg_h + torso_h * 0.55),
                          (0.045, 0.045, 0.28), shirt, R_local=rot_y(1.0))
            hx = x0 + 0.05 + math.sin(lean) * torso_h / 2
        else:
            stride = rng.uniform(0.0, 0.35)
            for sy, sgn in ((-1, 1), (1, -1)):
                self.part(CYLINDER, (x0, sy * 0.1, z_feet + leg_h / 2), (0.075, 0.075, leg_h / 2), trousers,
                          R_local=rot_y(sgn * stride))
            self.part(CYLINDER, (x0, 0, z_feet + leg_h + torso_h / 2), (min(depth / 2, 0.16), min(hw, 0.21), torso_h / 2),
                      shirt)
            for sy in (-1, 1):
                self.part(CYLINDER, (x0, sy * (min(hw, 0.21) + 0.05), z_feet + leg_h + torso_h * 0.5),
                          (0.045, 0.045, torso_h * 0.48), shirt, R_local=rot_y(sy * 0.15))
            hx = x0
        self.part(ELLIPSOID, (hx, 0, z_feet + height - head_r), (head_r, head_r * 0.9, head_r),
                  (0.9, 0.9, 0.9) if helmet else skin, mat=M_SKIN)

    def person(self):
        self.person_parts(0.0, 0.0, self.h, self.w, self.l)

    def cyclist(self, motor=False):
        col = _jitter(self.rng, CAR_PAINTS[self.rng.integers(len(CAR_PAINTS))], 0.05)
        self.bicycle_frame(self.l, col, motor=motor)
        seat_z = 0.72 if motor else 0.84
        self.person_parts(-0.15 * self.l, seat_z - 0.44 * self.h * 0.9, self.h - (seat_z - 0.44 * self.h * 0.9),
                          self.w, 0.3, riding=True, helmet=motor)

    def build(self):
        {CAR: self.car, TRUCK: self.truck, OTHER_VEHICLE: self.bus, PERSON: self.person,
         BICYCLIST: lambda: self.cyclist(False), MOTORCYCLIST: lambda: self.cyclist(True),
         BICYCLE: lambda: self.bicycle_frame(self.l, _jitter(self.rng, CAR_PAINTS[self.rng.integers(10)], 0.05)),
         MOTORCYCLE: lambda: self.bicycle_frame(self.l, _jitter(self.rng, CAR_PAINTS[self.rng.integers(10)], 0.05),
                                                motor=True)}[self.cls]()


def support(prims: Prims, n: int, u: np.ndarray) -> float:
    """Half extent of primitive n along the world unit vector u (exact for all three shapes)."""
    a = prims.R[n].T @ u * prims.half[n]                  # (3,) u in local axes, scaled
    if prims.kind[n] == BOX:
        return float(np.abs(a).sum())
    if prims.kind[n] == CYLINDER:
        return float(math.hypot(a[0], a[1]) + abs(a[2]))
    return float(np.linalg.norm(a))


# --------------------------------------------------------------------------- layout
@dataclass
class SceneObject:
    cls: int                 # learning id (1..8)
    box: np.ndarray          # (7,) LiDAR box [x, y, z, l, w, h, yaw], tight around its primitives
    inst: int                # index into Scene.objects (= Prims.inst)


@dataclass
class Scene:
    road: Road
    prims: Prims
    objects: list
    drive: np.ndarray        # (V, 3) LiDAR viewpoints of the short drive, the current pose first
    sun: np.ndarray          # (3,) unit vector towards the sun
    sky: tuple               # (horizon RGB, zenith RGB)
    haze: float              # metres: e-folding distance of the haze
    ground_tint: np.ndarray  # (3,) multiplicative tint of the ground colours


def _rect_poly(cx, cy, l, w, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    pts = [(cx + c * dx - s * dy, cy + s * dx + c * dy) for dx, dy in
           ((l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2), (l / 2, -w / 2))]
    return np.array(pts)


def _sat_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Separating distance of two convex polygons (4, 2) along their edge normals (<= 0: overlap).
    A lower bound of the true distance, exact for the overlap test."""
    best = -np.inf
    for poly in (a, b):
        for k in range(len(poly)):
            e = poly[(k + 1) % len(poly)] - poly[k]
            nrm = np.array([-e[1], e[0]]) / (np.hypot(*e) + 1e-12)
            pa, pb = a @ nrm, b @ nrm
            best = max(best, pb.min() - pa.max(), pa.min() - pb.max())
    return best


class Layout:
    """Places things without collisions: every thing claims a footprint polygon and a z range."""

    def __init__(self, rng, road: Road):
        self.rng, self.road = rng, road
        self.P = PrimList()
        self.polys, self.zr, self.boxes = [], [], np.zeros((0, 4))
        self.objects: list[SceneObject] = []

    def free(self, poly, zlo, zhi, clearance) -> bool:
        if len(self.polys):
            lo, hi = poly.min(0) - clearance, poly.max(0) + clearance
            cand = np.nonzero((self.boxes[:, 0] <= hi[0]) & (self.boxes[:, 2] >= lo[0])
                              & (self.boxes[:, 1] <= hi[1]) & (self.boxes[:, 3] >= lo[1]))[0]
            for k in cand:
                z0, z1 = self.zr[k]
                if z0 > zhi + clearance or z1 < zlo - clearance:
                    continue
                if _sat_gap(poly, self.polys[k]) < clearance:
                    return False
        return True

    def claim(self, poly, zlo, zhi):
        self.polys.append(poly)
        self.zr.append((zlo, zhi))
        self.boxes = np.vstack([self.boxes, np.concatenate([poly.min(0), poly.max(0)])[None]])

    def at(self, s, d):
        p = self.road.point(s, d)
        return float(p[0]), float(p[1]), float(self.road.tangent_angle(s))

    # ----- static world
    def box(self, s, d, l, w, h, cls, colour, *, z0=0.0, yaw_off=0.0, clearance=0.05, mat=M_PLAIN,
            tex=(1.0, 0.15), check=True) -> bool:
        x, y, yaw = self.at(s, d)
        yaw += yaw_off
        poly = _rect_poly(x, y, l, w, yaw)
        zlo, zhi = GROUND_Z + z0, GROUND_Z + z0 + h
        if check and not self.free(poly, zlo, zhi, clearance):
            return False
        self.P.add(BOX, (x, y, (zlo + zhi) / 2), (l / 2, w / 2, h / 2), cls, colour, yaw=yaw, mat=mat,
                   tex=(tex[0], tex[1], self.rng.uniform(0, 100)))
        self.claim(poly, zlo, zhi)
        return True

    def tree(self, s, d, scale=1.0) -> bool:
        rng = self.rng
        x, y, _ = self.at(s, d)
        tr = rng.uniform(0.13, 0.28) * scale
        cr = rng.uniform(1.4, 3.2) * scale
        crz = cr * rng.uniform(0.8, 1.3)
        cz = max(rng.uniform(2.4, 4.0) * scale + 0.4 * crz, 2.2 + crz)
        trunk_h = cz
        tpoly = _rect_poly(x, y, 2 * tr, 2 * tr, 0.0)
        if not self.free(tpoly, GROUND_Z, GROUND_Z + trunk_h, 0.15):
            return False
        bark = _jitter(rng, (0.33, 0.24, 0.16), 0.05)
        leaf = _jitter(rng, (0.20, 0.36, 0.14), 0.07)
        lobes = [((x, y, cz), (cr, cr * rng.uniform(0.85, 1.1), crz))]
        for _ in range(rng.integers(0, 3)):            # extra lobes make the crown irregular
            off = rng.normal(0, 0.45 * cr, 3)
            r2 = cr * rng.uniform(0.5, 0.8)
            lobes.append(((x + off[0], y + off[1], max(cz + off[2] * 0.5, 2.0 + r2)), (r2, r2, r2 * 0.9)))
        lo = np.min([np.subtract(c, h) for c, h in lobes], axis=0)
        hi = np.max([np.add(c, h) for c, h in lobes], axis=0)
        cpoly = _rect_poly((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[0] - lo[0], hi[1] - lo[1], 0.0)
        if not self.free(cpoly, GROUND_Z + lo[2], GROUND_Z + hi[2], 0.0):
            return False
        self.P.add(CYLINDER, (x, y, GROUND_Z + trunk_h / 2), (tr, tr, trunk_h / 2), TRUNK, bark,
                   tex=(4.0, 0.25, rng.uniform(0, 100)))
        for k, (c, h) in enumerate(lobes):
            self.P.add(ELLIPSOID, (c[0], c[1], GROUND_Z + c[2]), h, VEGETATION, _jitter(rng, leaf, 0.03 * (k > 0)),
                       yaw=0.0, mat=M_FOLIAGE, tex=(2.5, 0.45, rng.uniform(0, 100)))
        self.claim(tpoly, GROUND_Z, GROUND_Z + trunk_h)
        self.claim(cpoly, GROUND_Z + lo[2], GROUND_Z + hi[2])
        return True

    def bush(self, s, d, r, h) -> bool:
        x, y, _ = self.at(s, d)
        poly = _rect_poly(x, y, 2 * r, 2 * r, 0.0)
        if not self.free(poly, GROUND_Z, GROUND_Z + h, 0.1):
            return False
        self.P.add(ELLIPSOID, (x, y, GROUND_Z + h / 2), (r, r * self.rng.uniform(0.7, 1.0), h / 2), VEGETATION,
                   _jitter(self.rng, (0.22, 0.38, 0.15), 0.07), yaw=self.rng.uniform(0, math.pi),
                   mat=M_FOLIAGE, tex=(3.0, 0.45, self.rng.uniform(0, 100)))
        self.claim(poly, GROUND_Z, GROUND_Z + h)
        return True

    def lamp(self, s, d, sign) -> bool:
        rng = self.rng
        x, y, yaw = self.at(s, d)
        r, h = rng.uniform(0.07, 0.12), rng.uniform(5.0, 8.0)
        poly = _rect_poly(x, y, 2 * r, 2 * r, 0.0)
        if not self.free(poly, GROUND_Z, GROUND_Z + h, 0.3):
            return False
        grey = _jitter(rng, (0.45, 0.46, 0.48), 0.08)
        self.P.add(CYLINDER, (x, y, GROUND_Z + h / 2), (r, r, h / 2), POLE, grey, tex=(2.0, 0.1, 0.0))
        arm = rng.uniform(0.8, 1.8)
        ax, ay = -math.sin(yaw) * (-sign) * arm / 2, math.cos(yaw) * (-sign) * arm / 2
        self.P.add(BOX, (x + ax, y + ay, GROUND_Z + h - 0.1), (0.08, arm / 2, 0.06), POLE, grey, yaw=yaw)
        self.claim(poly, GROUND_Z, GROUND_Z + h)
        return True

    def sign(self, s, d) -> bool:
        rng = self.rng
        x, y, yaw = self.at(s, d)
        h = rng.uniform(2.2, 3.0)
        size = rng.uniform(0.28, 0.4)
        poly = _rect_poly(x, y, 2 * size + 0.1, 2 * size + 0.1, yaw)
        if not self.free(poly, GROUND_Z, GROUND_Z + h + 2 * size, 0.3):
            return False
        self.P.add(CYLINDER, (x, y, GROUND_Z + h / 2), (0.04, 0.04, h / 2), POLE, (0.55, 0.56, 0.58))
        col = [(0.75, 0.1, 0.1), (0.1, 0.25, 0.65), (0.9, 0.9, 0.9), (0.9, 0.75, 0.1)][rng.integers(4)]
        # the plate faces oncoming traffic: its thin axis along the road tangent
        if rng.random() < 0.5:
            self.P.add(BOX, (x, y, GROUND_Z + h + size * 0.6), (0.025, size, size), SIGN, col, yaw=yaw)
        else:
            R = rot_z(yaw) @ rot_y(math.pi / 2)
            self.P.add(CYLINDER, (x, y, GROUND_Z + h + size * 0.6), (size, size, 0.025), SIGN, col, R=R)
        self.claim(poly, GROUND_Z, GROUND_Z + h + 2 * size)
        return True

    # ----- objects
    def add_object(self, cls, s, d, yaw_off=0.0, lwh=None, clearance=0.3) -> bool:
        rng = self.rng
        l, w, h = sample_size(rng, cls) if lwh is None else lwh
        x, y, yaw = self.at(s, d)
        yaw = float(geometry.wrap_angle(yaw + yaw_off))
        poly = _rect_poly(x, y, l, w, yaw)
        if not self.free(poly, GROUND_Z, GROUND_Z + h, clearance):
            return False
        inst = len(self.objects)
        start = len(self.P.rows)
        ObjectBuilder(self.P, rng, (x, y), GROUND_Z, yaw, (l, w, h), cls, inst).build()
        box = self._tight_box(start, (x, y), yaw)
        self.objects.append(SceneObject(cls, box, inst))
        self.claim(_rect_poly(box[0], box[1], box[3], box[4], yaw), GROUND_Z, GROUND_Z + box[5])
        return True

    def _tight_box(self, start, xy, yaw) -> np.ndarray:
        sub = PrimList()
        sub.rows = self.P.rows[start:]
        pr = sub.finish()
        ux = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        uy = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        uz = np.array([0.0, 0.0, 1.0])
        ext = []
        for u in (ux, uy, uz):
            c = pr.centre @ u
            s = np.array([support(pr, n, u) for n in range(len(pr))])
            ext.append(((c - s).min(), (c + s).max()))
        (a0, a1), (b0, b1), (z0, z1) = ext
        cx, cy = (a0 + a1) / 2, (b0 + b1) / 2
        centre = cx * ux + cy * uy
        return np.array([centre[0], centre[1], (z0 + z1) / 2, a1 - a0, b1 - b0, z1 - z0, yaw])


def sample_road(rng) -> Road:
    lane_w = rng.uniform(2.75, 3.3)
    n_lanes = int(rng.choice([2, 2, 2, 2, 3, 4]))
    kappa = 0.0 if rng.random() < 0.5 else float(rng.choice([-1, 1]) * rng.uniform(1 / 250, 1 / 70))
    d0 = -lane_w / 2 - rng.uniform(0.0, 0.6)
    d1 = -lane_w / 2 + n_lanes * lane_w + rng.uniform(0.0, 0.6)
    park = tuple(float(rng.uniform(2.1, 2.5)) if rng.random() < 0.55 else 0.0 for _ in range(2))
    walk = tuple(float(rng.uniform(1.8, 4.0)) for _ in range(2))
    verge = tuple(int(TERRAIN if rng.random() < 0.9 else OTHER_GROUND) for _ in range(2))
    junction = float(rng.uniform(14, 45)) if rng.random() < 0.3 else None
    return Road(kappa=kappa, heading=float(rng.normal(0, 0.03)), lane_w=lane_w, d0=d0, d1=d1, park=park,
                walk=walk, verge=verge, junction_s=junction, junction_w=float(rng.uniform(7, 11)))


BUILDING_COLOURS = [(0.80, 0.75, 0.62), (0.86, 0.85, 0.82), (0.58, 0.30, 0.24), (0.55, 0.55, 0.56),
                    (0.85, 0.74, 0.48), (0.70, 0.62, 0.55), (0.62, 0.66, 0.70)]


def _build_side(L: Layout, side: int, s_lo=-20.0, s_hi=110.0):
    rng, road = L.rng, L.road
    sign, edge = road.side_edges()[side]
    pw, ww = road.park[side], road.walk[side]

    def dd(e):                  # distance e beyond the carriageway edge -> d
        return edge + sign * e

    # street furniture on the sidewalk
    kerb = pw + 0.5
    if ww >= 2.2 and rng.random() < 0.7:                      # tree-lined street
        s = rng.uniform(s_lo, s_lo + 10)
        step = rng.uniform(6, 11)
        while s < s_hi:
            if not road.in_junction(s, 2.0):
                L.tree(s, dd(kerb + 0.3), scale=rng.uniform(0.8, 1.1))
            s += step * rng.uniform(0.85, 1.15)
    s = rng.uniform(s_lo, s_lo + 20)
    while s < s_hi:
        if not road.in_junction(s, 1.0):
            L.lamp(s, dd(kerb), sign)
        s += rng.uniform(18, 35)
    for _ in range(rng.integers(0, 3)):
        s = rng.uniform(0, 50)
        if not road.in_junction(s, 1.0):
            L.sign(s, dd(kerb - 0.1))

    # zones beyond the sidewalk
    e0 = pw + ww
    seg_max = 30.0 if road.kappa == 0 else min(30.0, math.sqrt(3.0 / abs(road.kappa)))
    s = s_lo
    while s < s_hi:
        length = rng.uniform(10, seg_max + 8)
        kind = rng.choice(["building", "green", "lot"], p=[0.7, 0.26, 0.04])
        sa, sb = s, s + length
        if road.junction_s is not None and sa < road.junction_s + road.junction_w / 2 + ww + 1 and \
                sb > road.junction_s - road.junction_w / 2 - ww - 1:
            s = road.junction_s + road.junction_w / 2 + ww + 1.5
            continue
        if kind == "building":
            yard = rng.uniform(0.0, 4.0) if rng.random() < 0.8 else 0.0
            if yard > 1.0:                                       # front yard: fence or hedge at the line
                fence_e = e0 + 0.25
                if rng.random() < 0.6:
                    col = _jitter(rng, [(0.45, 0.33, 0.2), (0.45, 0.46, 0.47), (0.2, 0.3, 0.22)][rng.integers(3)])
                    L.box((sa + sb) / 2, dd(fence_e), length - 3.0, rng.uniform(0.05, 0.12), rng.uniform(0.9, 1.8),
                          FENCE, col, tex=(3.0, 0.25))
                else:
                    hw = rng.uniform(0.6, 1.3)
                    L.box((sa + sb) / 2, dd(fence_e + hw / 2), length - 3.0, hw, rng.uniform(0.8, 1.8),
                          VEGETATION, _jitter(rng, (0.2, 0.36, 0.14)), mat=M_FOLIAGE, tex=(3.0, 0.45))
                for _ in range(rng.integers(0, 3)):
                    L.bush(rng.uniform(sa + 1, sb - 1), dd(e0 + rng.uniform(1.5, yard + 0.5)),
                           rng.uniform(0.5, 1.3), rng.uniform(0.6, 1.8))
            depth = rng.uniform(7, 16)
            height = rng.uniform(6.0, 20.0)
            col = _jitter(rng, BUILDING_COLOURS[rng.integers(len(BUILDING_COLOURS))], 0.05)
            bl = length - rng.uniform(0.5, 3.0)
            ec = e0 + yard + 0.3 + depth / 2
            L.box((sa + sb) / 2, dd(ec), bl, depth, height, BUILDING, col, mat=M_FACADE, tex=(1.0, 0.12),
                  clearance=0.2)
            if rng.random() < 0.4:                               # a lower annex or a wing: non-box footprints
                wl = bl * rng.uniform(0.25, 0.5)
                ws = sa + (wl / 2 + 0.5 if rng.random() < 0.5 else length - wl / 2 - 0.5)
                L.box(ws, dd(ec - depth / 2 - 1.2), wl, 2.4, height * rng.uniform(0.3, 0.6), BUILDING,
                      _jitter(rng, col, 0.04), mat=M_FACADE, tex=(1.0, 0.12), clearance=0.0, check=False)
            if rng.random() < 0.6:                               # a side fence between plots
                L.box(sb - 0.3, dd(e0 + 0.3 + yard / 2), 0.08, max(yard, 0.5), rng.uniform(1.0, 1.8), FENCE,
                      _jitter(rng, (0.45, 0.33, 0.2)), yaw_off=0.0, tex=(3.0, 0.25))
        elif kind == "green":
            if rng.random() < 0.7:
                hw = rng.uniform(0.8, 2.0)
                L.box((sa + sb) / 2, dd(e0 + 0.3 + hw / 2), length - 1.0, hw, rng.uniform(0.8, 2.0), VEGETATION,
                      _jitter(rng, (0.2, 0.36, 0.14)), mat=M_FOLIAGE, tex=(3.0, 0.45))
            else:
                L.box((sa + sb) / 2, dd(e0 + 0.25), length - 1.0, 0.08, rng.uniform(1.0, 2.0), FENCE,
                      _jitter(rng, (0.4, 0.42, 0.4)), tex=(3.0, 0.25))
            for _ in range(int(rng.integers(4, 11))):
                L.tree(rng.uniform(sa, sb), dd(e0 + rng.uniform(2.0, 16.0)), scale=rng.uniform(0.9, 1.4))
            for _ in range(int(rng.integers(3, 9))):
                L.bush(rng.uniform(sa, sb), dd(e0 + rng.uniform(1.0, 18.0)), rng.uniform(0.8, 2.6),
                       rng.uniform(1.2, 3.0))
        else:                                                     # parking lot with cars nose-in
            lot_depth = rng.uniform(6, 12)
            lo_d, hi_d = sorted((dd(e0), dd(e0 + lot_depth)))
            road.patches.append((sa, sb, lo_d, hi_d, PARKING))
            x = sa + 1.5
            while x < sb - 1.5:
                if rng.random() < 0.75:
                    L.add_object(CAR, x, dd(e0 + 2.8), yaw_off=math.pi / 2 + (math.pi if rng.random() < 0.5 else 0)
                                 + rng.normal(0, 0.05))
                x += rng.uniform(2.4, 3.0)
        s = sb


def _place_objects(L: Layout):
    rng, road = L.rng, L.road
    n_lanes = int(round((road.d1 - road.d0) / road.lane_w))
    n_same = (n_lanes + 1) // 2
    # parked rows on the parking strips: narrow gaps, both directions
    for side in (0, 1):
        sign, edge = road.side_edges()[side]
        pw = road.park[side]
        if pw <= 0:
            continue
        s = rng.uniform(-14, -2)
        while s < 80:
            cls = rng.choice([CAR, TRUCK, OTHER_VEHICLE, MOTORCYCLE], p=[0.9, 0.04, 0.02, 0.04])
            lwh = sample_size(rng, cls)
            sc = s + lwh[0] / 2
            if road.in_junction(sc, lwh[0] / 2 + 1.0):
                s = road.junction_s + road.junction_w / 2 + max(road.walk) + 1.0
                continue
            e = pw / 2 + rng.normal(0, 0.08)
            flip = math.pi if rng.random() < 0.3 else 0.0
            L.add_object(int(cls), sc, edge + sign * e, yaw_off=flip + rng.normal(0, 0.03), lwh=lwh, clearance=0.25)
            u = rng.random()
            s = sc + lwh[0] / 2 + (rng.uniform(0.3, 1.2) if u < 0.7 else rng.uniform(1.5, 6) if u < 0.9
                                   else rng.uniform(6, 15))
    # traffic in the lanes (not in the ego's own spot)
    for k in range(n_lanes):
        dc = road.d0 + (k + 0.5) * road.lane_w if k else 0.0
        opposite = k >= n_same
        n = int(rng.poisson(1.3)) + (1 if k == 0 and rng.random() < 0.6 else 0)
        for _ in range(n):
            cls = int(rng.choice([CAR, TRUCK, OTHER_VEHICLE, MOTORCYCLIST], p=[0.8, 0.07, 0.05, 0.08]))
            s = rng.uniform(7, 60) if k == 0 else rng.uniform(-8, 70)
            L.add_object(cls, s, dc + rng.normal(0, 0.2), yaw_off=(math.pi if opposite else 0.0) + rng.normal(0, 0.02),
                         clearance=1.0)
    # cyclists near the kerbs
    for _ in range(int(rng.choice([0, 1, 1, 2, 3]))):
        side = int(rng.random() < 0.3)
        sign, edge = road.side_edges()[side]
        d = edge - sign * rng.uniform(0.5, 1.0) if road.park[side] == 0 or rng.random() < 0.5 else edge - sign * 2.0
        L.add_object(BICYCLIST, rng.uniform(3, 45), d, yaw_off=(math.pi if side else 0.0) + rng.normal(0, 0.05))
    # pedestrians on the sidewalks, some crossing
    for _ in range(int(rng.integers(2, 8))):
        side = int(rng.integers(2))
        sign, edge = road.side_edges()[side]
        pw, ww = road.park[side], road.walk[side]
        if rng.random() < 0.8:
            d = edge + sign * (pw + rng.uniform(0.4, ww - 0.3))
            yaw = rng.choice([0.0, math.pi]) + rng.normal(0, 0.3)
        else:
            d = rng.uniform(road.d0 + 0.5, road.d1 - 0.5)
            yaw = rng.choice([-1, 1]) * math.pi / 2 + rng.normal(0, 0.2)
        L.add_object(PERSON, rng.uniform(2, 50), d, yaw_off=yaw, clearance=0.25)
    # parked two-wheelers on the sidewalks
    for _ in range(int(rng.choice([0, 0, 1, 2, 3]))):
        side = int(rng.integers(2))
        sign, edge = road.side_edges()[side]
        pw, ww = road.park[side], road.walk[side]
        cls = BICYCLE if rng.random() < 0.65 else MOTORCYCLE
        L.add_object(cls, rng.uniform(2, 45), edge + sign * (pw + ww - 0.6),
                     yaw_off=rng.choice([0.0, math.pi, math.pi / 2]) + rng.normal(0, 0.1), clearance=0.25)


DRIVE_S = (0.0, 8.0, 16.0, 24.0, 32.0, 42.0)      # arc lengths of the simulated drive's LiDAR poses


def generate_scene(rng: np.random.Generator) -> Scene:
    """A random street scene (static world + objects) in the LiDAR frame of the current pose."""
    road = sample_road(rng)
    L = Layout(rng, road)
    L.claim(_rect_poly(0.0, 0.0, 9.0, 2.6, road.heading), GROUND_Z, GROUND_Z + 2.0)   # the ego car
    for side in (0, 1):
        _build_side(L, side)
    _place_objects(L)
    prims = L.P.finish()
    drive = [(0.0, 0.0, 0.0)]
    for s in DRIVE_S[1:]:
        x, y, _ = L.at(s, 0.0)
        if L.free(_rect_poly(x, y, 0.2, 0.2, 0.0), -1.0, 0.5, 1.0):
            drive.append((x, y, 0.0))
    sun_az, sun_el = rng.uniform(-math.pi, math.pi), rng.uniform(0.35, 1.0)
    sun = np.array([math.cos(sun_el) * math.cos(sun_az), math.cos(sun_el) * math.sin(sun_az), math.sin(sun_el)])
    horizon = _jitter(rng, (0.80, 0.83, 0.86), 0.04)
    zenith = _jitter(rng, (0.42, 0.58, 0.82), 0.06)
    return Scene(road=road, prims=prims, objects=L.objects, drive=np.array(drive), sun=sun, sky=(horizon, zenith),
                 haze=float(rng.uniform(150, 400)), ground_tint=rng.uniform(0.9, 1.1, 3))


# --------------------------------------------------------------------------- one frame
def frame_rng(seed: int, index: int) -> np.random.Generator:
    """The frame's own random stream: independent of every other frame and of the worker."""
    if seed < 0 or index < 0:
        raise ValueError(f"seed and frame index must be >= 0, got seed={seed}, index={index}")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), int(index)])))


def _kitti_objects(scene: Scene, cam: Camera, pid: np.ndarray, sil: dict, min_visible: int = 5):
    """KITTI label_2 objects (and their LiDAR boxes) of the objects the camera sees.

    3D box rounded to 0.01 (KITTI's precision); bbox = the projected corners (full P2,
    R0_rect = I) clipped to the image; truncated = 1 - clipped / unclipped bbox area;
    occluded from the render: 0 if >= 90 % of the unoccluded silhouette is visible, 1 if >= 40 %,
    else 2.  Objects with fewer than ``min_visible`` visible pixels, or with a corner less than
    0.1 m in front of the camera, are left out (as KITTI annotates what is in the image)."""
    from .kitti_object import KittiObject

    W, H = cam.size
    inst_of_pid = scene.prims.inst
    vis_inst = np.where(pid >= 0, inst_of_pid[np.maximum(pid, 0)], -1)
    counts = np.bincount(vis_inst[vis_inst >= 0].ravel(), minlength=len(scene.objects))
    out, boxes, cls = [], [], []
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
    return out, np.array(boxes).reshape(-1, 7), np.array(cls, dtype=np.int64)


FOLIAGE_DEPTH_VOXELS = 3     # LiDAR beams penetrate foliage: vegetation within 0.6 m of an observed voxel is observed
LIDAR_REFLECTIVITY = np.array([0, .7, .5, .5, .6, .6, .3, .35, .35, .12, .15, .25, .2, .3, .35, .3, .25, .3, .4, .9])


def generate_frame(seed: int, index: int, camera: Camera) -> dict:
    """Build, render and label one frame.  Returns numpy arrays (no files written):

    image (H, W, 3) uint8 RGB; depth (H, W) float32 z in the frame of Tr (0 = sky);
    labels (256, 256, 32) uint8 learning ids; invalid, occluded, bin (256, 256, 32) bool;
    scan (N, 4) float32 x, y, z, intensity of the current pose; kitti (list of KittiObject);
    boxes (n, 7) LiDAR boxes of ``kitti``; box_cls (n,) learning ids; scene; timings (s).
    """
    from . import synthetic_render as R

    tm = {}
    t0 = time.perf_counter()
    rng = frame_rng(seed, index)
    scene = generate_scene(rng)
    prims = scene.prims
    W, H = camera.size
    tm["scene"] = time.perf_counter() - t0
    # ---- camera
    t0 = time.perf_counter()
    origin, dirs, z0 = R.camera_rays(camera.P2, camera.Tr, W, H)
    rects = [[tuple(r)] for r in R.camera_rects(prims, camera.P2, camera.Tr, W, H)]
    t, pid, nrm, sil = R.cast(origin, dirs, prims, rects, GROUND_Z, silhouettes=True)
    depth = np.where(np.isfinite(t), t + z0, 0.0).astype(np.float32)
    depth[depth > 255.0] = 0.0                       # beyond the KITTI depth PNG's range: no value
    image = R.shade(scene, origin, dirs, t, pid, nrm, rng, GROUND_Z)
    tm["camera"] = time.perf_counter() - t0
    # ---- voxels
    t0 = time.perf_counter()
    labels = R.voxelise(prims, scene.road)
    tm["voxelise"] = time.perf_counter() - t0
    # ---- LiDAR scans of the drive, visibility
    t0 = time.perf_counter()
    ldirs = R.lidar_rays()
    n_vox = labels.size
    observed = np.zeros(n_vox, dtype=bool)
    bin_mask = np.zeros(n_vox, dtype=bool)
    occluded = None
    scan = None
    for k, vp in enumerate(scene.drive):
        lr = R.lidar_rects(prims, vp)
        lt, lpid, _, _ = R.cast(vp, ldirs, prims, lr, GROUND_Z, normals=False, max_dist=R.LIDAR_MAX_RANGE)
        rng_img = np.where(np.isfinite(lt), lt, R.LIDAR_MAX_RANGE).astype(np.float32)
        hits = np.isfinite(lt)
        pts = vp + lt[hits][:, None] * ldirs[hits]
        flat = R.points_to_flat_index(pts)
        if k == 0:                                   # the current pose: all voxels
            seen, behind = R.observed_by_lidar(rng_img, vp, return_behind=True)
            observed |= seen.reshape(-1)
            occluded = behind.reshape(-1)            # behind the first surface seen from the current pose
            occluded[flat] = False
            bin_mask[flat] = True
            hp = lpid[hits]
            cls = np.where(hp >= 0, prims.cls[np.maximum(hp, 0)], scene.road.ground_class(pts[:, 0], pts[:, 1]))
            inten = np.clip(LIDAR_REFLECTIVITY[cls] * (1.0 - 0.004 * lt[hits]) + rng.normal(0, 0.02, len(cls)), 0, 1)
            scan = np.c_[pts, inten].astype(np.float32)
            # the camera is a viewpoint too: free space in front of the rendered depth, and its hits
            observed |= R.observed_by_camera(depth, camera.P2 @ camera.Tr, camera.Tr).reshape(-1)
            hit = np.isfinite(t)
            observed[R.points_to_flat_index(origin + t[hit][:, None] * dirs[hit])] = True
        else:                                        # later poses: only what is still unobserved
            cand = np.flatnonzero(~observed)
            observed[cand[R.observed_by_lidar(rng_img, vp, candidates=cand)]] = True
        observed[flat] = True
    observed = R.penetrate_foliage(observed.reshape(labels.shape), labels == VEGETATION, FOLIAGE_DEPTH_VOXELS)
    tm["visibility"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    kitti, boxes, box_cls = _kitti_objects(scene, camera, pid, sil)
    tm["boxes"] = time.perf_counter() - t0
    return dict(image=image, depth=depth, labels=labels, invalid=~observed,
                occluded=occluded.reshape(labels.shape), bin=bin_mask.reshape(labels.shape), scan=scan,
                kitti=kitti, boxes=boxes, box_cls=box_cls, scene=scene, pid=pid, timings=tm)


# --------------------------------------------------------------------------- data sets
TRAIN_SEQUENCES = ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10")   # SemanticKITTI's train split
VAL_SEQUENCE = "08"
VAL_INDEX_OFFSET = 10_000_000          # RNG index of val frame j: independent of the number of train frames


@dataclass(frozen=True)
class FrameSpec:
    split: str               # "train" | "val"
    sequence: str            # SemanticKITTI sequence
    frame: str               # 6-digit id within the sequence
    object_id: str           # 6-digit id in the KITTI-object tree
    index: int               # RNG stream index


def plan_frames(n_train: int, n_val: int, per_sequence: int) -> list[FrameSpec]:
    """Train frames fill sequences 00-07, 09, 10 in order (``per_sequence`` each), val frames go to
    sequence 08; KITTI-object ids run over train then val frames."""
    for name, v in (("--frames", n_train), ("--val-frames", n_val), ("--frames-per-sequence", per_sequence)):
        if not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
    if per_sequence == 0:
        raise ValueError("--frames-per-sequence must be at least 1")
    if n_train > per_sequence * len(TRAIN_SEQUENCES):
        raise ValueError(f"--frames {n_train} does not fit {len(TRAIN_SEQUENCES)} train sequences of "
                         f"--frames-per-sequence {per_sequence}; raise --frames-per-sequence")
    if n_train + n_val == 0:
        raise ValueError("nothing to generate: --frames and --val-frames are both 0")
    specs = [FrameSpec("train", TRAIN_SEQUENCES[j // per_sequence], f"{j % per_sequence:06d}", f"{j:06d}", j)
             for j in range(n_train)]
    specs += [FrameSpec("val", VAL_SEQUENCE, f"{j:06d}", f"{n_train + j:06d}", VAL_INDEX_OFFSET + j)
              for j in range(n_val)]
    return specs


def write_frame(out, spec: FrameSpec, seed: int, frame: dict | None = None) -> dict:
    """Generate one frame and write it into both trees under ``out``; returns its statistics.

    Every file goes through ``io_utils`` (temp + rename); the image of each tree is written
    last, and readers list frames by their image (``list_frames``, ``list_object_frames``),
    so an interrupted run never leaves a frame that looks complete but is not.  ``frame``: the
    output of ``generate_frame(seed, spec.index, camera_for_sequence(spec.sequence))`` if the
    caller has it already.
    """
    from pathlib import Path

    from .. import classes
    from . import kitti_object as ko
    from . import semantic_kitti as sk

    out = Path(out)
    cam = camera_for_sequence(spec.sequence)
    t0 = time.perf_counter()
    f = generate_frame(seed, spec.index, cam) if frame is None else frame
    t_gen = time.perf_counter() - t0
    t0 = time.perf_counter()
    p = sk.frame_paths(out / "semantic_kitti", spec.sequence, spec.frame)
    sk.write_label(p["label"], classes.to_raw(f["labels"]))
    sk.write_bits(p["invalid"], f["invalid"])
    sk.write_bits(p["bin"], f["bin"])
    sk.write_bits(p["occluded"], f["occluded"])
    sk.write_depth(p["depth"], f["depth"])
    ko.write_label_2(p["label_2"], f["kitti"])
    sk.write_velodyne(p["velodyne"], f["scan"])
    sk.write_image(p["image"], f["image"])                       # last: the frame now exists
    q = ko.object_paths(out / "kitti_object", spec.object_id)
    ko.write_label_2(q["label_2"], f["kitti"])
    ko.write_object_calib(q["calib"], cam.object_calib())
    sk.write_velodyne(q["velodyne"], f["scan"])
    sk.write_image(q["image"], f["image"])                       # last
    t_write = time.perf_counter() - t0
    valid = ~f["invalid"]
    return dict(spec=spec, counts_valid=np.bincount(f["labels"][valid], minlength=20),
                counts_all=np.bincount(f["labels"].ravel(), minlength=20),
                objects=np.bincount(f["box_cls"], minlength=9), invalid=float(f["invalid"].mean()),
                occluded=float(f["occluded"].mean()), t_generate=t_gen, t_write=t_write, timings=f["timings"])


def benchmark_frame(sequence: str = "00", seed: int = 0, index: int = 0, repeat: int = 3) -> dict:
    """Seconds to generate one full-resolution frame (scene + 1241x376 render + 256x256x32
    voxels + invalid / occluded / bin masks + boxes), best of ``repeat`` after a warm-up."""
    cam = camera_for_sequence(sequence)
    generate_frame(seed, index, cam)
    best, parts = math.inf, None
    for r in range(repeat):
        t0 = time.perf_counter()
        f = generate_frame(seed, index + 1 + r, cam)
        dt = time.perf_counter() - t0
        if dt < best:
            best, parts = dt, f["timings"]
    return {"seconds": best, "parts": parts, "image_size": cam.size, "grid": FULL_DIMS}
