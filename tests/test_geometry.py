"""geometry.py against slow, obviously correct references (float64, random inputs)."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from ocsop_lite import geometry as g
from ocsop_lite.data import kitti_object as ko

from conftest import tiny_calib


def _random_rigid(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.normal(size=3)
    return T


def test_voxel_centres_loop():
    dims, vs, origin = (4, 3, 2), 0.8, (0.0, -25.6, -2.0)
    c = g.voxel_centres(dims, vs, origin)
    for i, j, k in itertools.product(*map(range, dims)):
        assert np.allclose(c[i, j, k], [origin[0] + (i + 0.5) * vs, origin[1] + (j + 0.5) * vs, origin[2] + (k + 0.5) * vs])
    idx, inside = g.points_to_voxel_index(c.reshape(-1, 3), dims, vs, origin)
    assert inside.all() and np.array_equal(idx, np.array(list(itertools.product(*map(range, dims)))))


def test_vox2pix_matches_per_voxel_loop():
    calib = tiny_calib()
    K = calib["P2"][:3, :3]
    a, b = 0.03, -0.02                                   # a slightly tilted rig, like the real Tr
    Rz = np.array([[np.cos(a), -np.sin(a), 0, 0], [np.sin(a), np.cos(a), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    Ry = np.array([[np.cos(b), 0, np.sin(b), 0], [0, 1, 0, 0], [-np.sin(b), 0, np.cos(b), 0], [0, 0, 0, 1]])
    T = calib["Tr"] @ Rz @ Ry
    dims, vs = (16, 16, 4), 3.2
    uv, pix, depth, fov = g.vox2pix(T, K, dims, vs)
    n = 0
    for i, j, k in itertools.product(*map(range, dims)):
        p = np.array([(i + 0.5) * vs, -25.6 + (j + 0.5) * vs, -2.0 + (k + 0.5) * vs, 1.0])
        cam = T @ p
        u = (K[0, 0] * cam[0] + K[0, 2] * cam[2]) / cam[2]
        v = (K[1, 1] * cam[1] + K[1, 2] * cam[2]) / cam[2]
        ru, rv = round(u), round(v)                          # Python round: half to even, as np.round
        inside = 0 <= ru < 1220 and 0 <= rv < 370 and cam[2] > 0
        assert np.allclose(uv[n], [u, v]) and math.isclose(depth[n], cam[2])
        assert fov[n] == inside and (not inside or tuple(pix[n]) == (ru, rv))
        n += 1
    assert 0 < fov.sum() < fov.size
    assert np.array_equal(g.fov_mask(T, K, dims, vs), fov.reshape(dims))


def test_project_points_random_rigid():
    rng = np.random.default_rng(1)
    T = _random_rigid(rng)
    K = np.array([[500.0, 0.3, 320.0], [0, 480.0, 200.0], [0, 0, 1]])
    pts = rng.normal(size=(50, 3)) * 10
    uv, z = g.project_points(pts, T, K)
    for p, (u, v), zz in zip(pts, uv, z):
        h = K @ (T[:3, :3] @ p + T[:3, 3])
        assert np.allclose([u, v, zz], [h[0] / h[2], h[1] / h[2], h[2]])


def test_scale_intrinsics_pixel_centres():
    K = tiny_calib()["P2"][:3, :3]
    s = 0.25
    Ks = g.scale_intrinsics(K, s, s)
    # a pixel centre c in the full image lands at (c + 0.5) * s - 0.5 in the resized one
    pts = np.array([[3.0, 1.0, 10.0], [-2.0, 0.5, 30.0]])
    uv, _ = g.project_points(pts, np.eye(4), K)
    uvs, _ = g.project_points(pts, np.eye(4), Ks)
    assert np.allclose(uvs, (uv + 0.5) * s - 0.5)


def test_box_round_trips():
    rng = np.random.default_rng(2)
    a = 0.02
    R0 = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T = g.rect_from_velo(R0, tiny_calib()["Tr"])
    boxes = np.column_stack([rng.uniform(5, 45, 20), rng.uniform(-20, 20, 20), rng.uniform(-1.5, 1, 20),
                             rng.uniform(0.5, 5, 20), rng.uniform(0.5, 2.5, 20), rng.uniform(1, 3, 20),
                             rng.uniform(-np.pi, np.pi, 20)])
    loc, hwl, ry = g.lidar_box_to_camera(boxes, T)
    back = g.camera_box_to_lidar(loc, hwl, ry, T)
    assert np.allclose(back[:, :6], boxes[:, :6], atol=1e-9)
    assert np.allclose(g.wrap_angle(back[:, 6] - boxes[:, 6]), 0, atol=1e-9)
    # heading: KITTI ry = 0 faces the camera's +x (right) = LiDAR -y (Tr here maps x_cam = -y_lidar)
    b = g.camera_box_to_lidar([0, 1, 10], [1.5, 1.6, 4.0], 0.0, tiny_calib()["Tr"])
    assert np.isclose(b[0, 6], -np.pi / 2)
    w = g.wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, 0.1]))
    assert np.all((w >= -np.pi) & (w < np.pi)) and np.isclose(w[3], 0.1)


def test_box_corners_and_points_in_boxes_loop():
    rng = np.random.default_rng(3)
    boxes = np.column_stack([rng.uniform(-3, 3, 5), rng.uniform(-3, 3, 5), rng.uniform(-1, 1, 5),
                             rng.uniform(1, 4, 5), rng.uniform(1, 3, 5), rng.uniform(1, 2, 5),
                             rng.uniform(-np.pi, np.pi, 5)])
    corners = g.box_corners(boxes)
    pts = rng.uniform(-5, 5, (400, 3))
    inside = g.points_in_boxes(pts, boxes)
    for m, (x, y, z, l, w, h, yaw) in enumerate(boxes):
        assert np.allclose(corners[m].mean(0), [x, y, z])
        # the 8 corners are the box extremes: +-l/2 along the heading, +-w/2 across, +-h/2 up
        d = corners[m] - [x, y, z]
        along = d[:, 0] * np.cos(yaw) + d[:, 1] * np.sin(yaw)
        across = -d[:, 0] * np.sin(yaw) + d[:, 1] * np.cos(yaw)
        assert np.allclose(np.abs(along), l / 2) and np.allclose(np.abs(across), w / 2)
        assert np.allclose(np.abs(d[:, 2]), h / 2)
        for n, p in enumerate(pts):
            q = p - [x, y, z]
            lx = math.cos(-yaw) * q[0] - math.sin(-yaw) * q[1]
            ly = math.sin(-yaw) * q[0] + math.cos(-yaw) * q[1]
            assert inside[m, n] == (abs(lx) <= l / 2 and abs(ly) <= w / 2 and abs(q[2]) <= h / 2)
    assert inside.any()


def test_known_box_projects_onto_its_2d_bbox():
    # an axis-aligned box straight ahead in a pinhole camera with T = identity-like rig
    calib = tiny_calib()
    K = np.array([[700.0, 0, 600.0], [0, 700.0, 180.0], [0, 0, 1]])
    P = np.hstack([K, np.zeros((3, 1))])
    T = calib["Tr"].copy()
    T[2, 3] = 0.0                                           # rect = (-y, -z, x)
    box = np.array([[10.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0]])   # x 9..11, y -0.5..0.5, z -0.5..0.5
    bb = g.box_to_2d_bbox(box, P, T)[0]
    # extremes: nearest face (x = 9) gives the widest extent: u = 600 -+ 700 * 0.5 / 9
    assert np.allclose(bb, [600 - 700 * 0.5 / 9, 180 - 700 * 0.5 / 9, 600 + 700 * 0.5 / 9, 180 + 700 * 0.5 / 9])
    clipped = g.box_to_2d_bbox(box, P, T, img_w=620, img_h=200)[0]
    assert clipped[2] == 619 and clipped[3] == 199


def test_real_boxes_project_onto_their_label_bbox(kitti_samples):
    root = kitti_samples / "kitti_object" / "training"
    calib = ko.read_object_calib(root / "calib" / "000001.txt")
    T = ko.velo_to_rect(calib)
    objs = [o for o in ko.read_label_2(root / "label_2" / "000001.txt") if o.type != "DontCare"]
    boxes = g.camera_box_to_lidar(np.stack([o.location for o in objs]), np.stack([o.dims_hwl for o in objs]),
                                  np.array([o.rotation_y for o in objs]), T)
    bb = g.box_to_2d_bbox(boxes, calib["P2"], T)
    assert np.abs(bb - np.stack([o.bbox for o in objs])).max() < 1.5      # pixels (annotation rounding)


def _downsample_loop(label, s, thr=0.95):
    X, Y, Z = label.shape
    out = np.zeros((X // s, Y // s, Z // s), np.uint8)
    for i, j, k in itertools.product(range(X // s), range(Y // s), range(Z // s)):
        block = label[i * s:(i + 1) * s, j * s:(j + 1) * s, k * s:(k + 1) * s].reshape(-1)
        n0, n255 = int((block == 0).sum()), int((block == 255).sum())
        if n0 + n255 > thr * block.size:
            out[i, j, k] = 0 if n0 > n255 else 255
        else:
            sem = block[(block != 0) & (block != 255)]
            out[i, j, k] = np.argmax(np.bincount(sem))     # smallest id on ties
    return out


def test_downsample_hand_made():
    lab = np.zeros((4, 4, 4), np.uint8)
    lab[:2, :2, :2] = 9                                      # block (0,0,0): all road
    lab[2:, :2, :2] = 255                                    # block (1,0,0): all unknown
    lab[:2, 2:, :2] = [[[1, 1], [2, 2]], [[2, 2], [0, 0]]]   # block (0,1,0): 2 cars, 4 bicycles, 2 empty -> 2
    lab[2:, 2:, :2] = 0
    lab[2, 2, 0] = 13                                        # block (1,1,0): 7 of 8 empty = 87.5 % < 95 % -> 13
    lab[:2, :2, 2:] = [[[1, 2], [0, 0]], [[0, 0], [0, 0]]]   # block (0,0,1): car/bicycle tie -> 1
    lab[2:, :2, 2:] = [[[0, 255], [0, 255]], [[0, 255], [0, 255]]]   # 4 empty, 4 unknown: tie -> 255
    out = g.downsample_labels(lab, 2)
    assert out[0, 0, 0] == 9 and out[1, 0, 0] == 255 and out[0, 1, 0] == 2
    assert out[1, 1, 0] == 13
    assert out[0, 0, 1] == 1 and out[1, 0, 1] == 255
    assert np.array_equal(out, _downsample_loop(lab, 2))
    assert np.array_equal(g.downsample_labels(lab, 1), lab)


@pytest.mark.parametrize("s", [2, 4])
def test_downsample_matches_loop_random(s):
    rng = np.random.default_rng(s)
    lab = rng.choice(np.array([0, 0, 0, 0, 255, 1, 9, 13, 15], np.uint8), size=(16, 16, 8))
    lab[:8, :8] = 0                                          # mostly-empty blocks exercise the 95 % rule
    lab[0, 0, 0] = 15
    assert np.array_equal(g.downsample_labels(lab, s), _downsample_loop(lab, s))
    with pytest.raises(ValueError, match="not divisible"):
        g.downsample_labels(lab[:15], s)


def test_crop_top_left_sizes():
    for w, h in ((1241, 376), (1226, 370), (1242, 375), (1220, 370)):
        img = np.arange(h * w * 3, dtype=np.int64).reshape(h, w, 3)
        c = g.crop_top_left(img)
        assert c.shape == (370, 1220, 3) and np.array_equal(c, img[:370, :1220])
    with pytest.raises(ValueError, match="1219x370 is smaller"):
        g.crop_top_left(np.zeros((370, 1219, 3)))
