"""``python -m ocsop_lite inspect``: what one SemanticKITTI or KITTI-object frame holds.

    python -m ocsop_lite inspect --root DIR --sequence 08 --frame 000000 [--json] [--zshift]
    python -m ocsop_lite inspect --kitti-object DIR --frame 000000 [--json]

SemanticKITTI layout: ``image_size`` [W, H], ``occupied`` (voxels set in ``.bin``), ``invalid``
(set in ``.invalid``), ``occluded``, ``fov_voxels`` (voxels of the 256x256x32 grid whose centre
projects into the 1220x370 top-left crop with z > 0, MonoScene's rule with K = P2[:3, :3],
T = Tr) and ``class_counts`` (learning classes of the ``.label``, unlabelled raw ids counted as
``unknown``) when a ``.label`` exists; counts are null for files that are absent.
KITTI object: each non-DontCare row of ``label_2`` as ``{"type", "center", "size", "yaw",
"points_inside"}``, the box in the LiDAR frame (geometric centre, size [l, w, h], yaw around
+z) and the number of velodyne points inside it (null without a scan).
With ``--json`` the output is exactly one JSON object. Bad files stop with ``error: FILE: ...``.
"""
from __future__ import annotations

import json

import numpy as np

from .. import classes, geometry
from ..config import get_config
from ..data import dataset as D
from ..data import kitti_object as ko
from ..data import semantic_kitti as sk
from ..errors import UserError


def add_arguments(p) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--root", help="SemanticKITTI-layout root (holds sequences/SS/...)")
    src.add_argument("--kitti-object", metavar="DIR", help="KITTI 3D-object root (holds training/...)")
    p.add_argument("--sequence", help="2-digit sequence, with --root (e.g. 08)")
    p.add_argument("--frame", required=True, help="6-digit frame id, e.g. 000000")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
    p.add_argument("--zshift", action="store_true",
                   help="undo the one-voxel z shift of pre-2020-08 SemanticKITTI grids (stored k = true k-1)")


def inspect_semantic_kitti(root, sequence: str, frame: str, zshift: bool = False) -> dict:
    cfg = get_config("full")                                   # the 256x256x32 grid, 1220x370 crop
    p = sk.frame_paths(root, sequence, frame)
    _crop, (W, H) = D.load_cropped_image(p["image"], cfg)
    calib = sk.read_calib(p["calib"])
    K, T = sk.cam_params(calib)
    fov = geometry.fov_mask(T, K)                              # (256, 256, 32)
    out = {"root": str(root), "sequence": sequence, "frame": frame, "image_size": [W, H],
           "zshift": zshift}
    for suffix, key in (("bin", "occupied"), ("invalid", "invalid"), ("occluded", "occluded")):
        out[key] = int(sk.read_bits(p[suffix], zshift=zshift).sum()) if p[suffix].exists() else None
    out["fov_voxels"] = int(fov.sum())
    if p["label"].exists():
        learn = classes.to_learning(sk.read_label(p["label"], zshift=zshift))
        counts = np.bincount(learn.reshape(-1), minlength=256)
        out["class_counts"] = {name: int(counts[i]) for i, name in enumerate(classes.CLASS_NAMES)}
        out["class_counts"]["unknown"] = int(counts[classes.IGNORE])
    else:
        out["class_counts"] = None
    out["velodyne_points"] = int(len(sk.read_velodyne(p["velodyne"]))) if p["velodyne"].exists() else None
    out["depth_png"] = p["depth"].exists()
    if p["label_2"].exists():
        out["objects"] = _objects(ko.read_label_2(p["label_2"]), T, p["velodyne"])
    return out


def _objects(objs, velo_to_rect, velo_path) -> list[dict]:
    objs = [o for o in objs if o.type != "DontCare"]
    if not objs:
        return []
    boxes = geometry.camera_box_to_lidar(np.stack([o.location for o in objs]), np.stack([o.dims_hwl for o in objs]),
                                         np.array([o.rotation_y for o in objs]), velo_to_rect)   # (N, 7)
    inside = None
    if velo_path.exists():
        pts = sk.read_velodyne(velo_path)
        inside = geometry.points_in_boxes(pts[:, :3], boxes).sum(axis=1)                     # (N,)
    return [{"type": o.type, "center": [round(float(v), 4) for v in b[:3]],
             "size": [round(float(v), 4) for v in b[3:6]], "yaw": round(float(b[6]), 4),
             "points_inside": None if inside is None else int(inside[n])}
            for n, (o, b) in enumerate(zip(objs, boxes))]


def inspect_kitti_object(root, frame: str) -> dict:
    cfg = get_config("full")
    p = ko.object_paths(root, frame)
    _crop, (W, H) = D.load_cropped_image(p["image"], cfg)
    calib = ko.read_object_calib(p["calib"])
    T = ko.velo_to_rect(calib)
    return {"root": str(root), "frame": frame, "image_size": [W, H],
            "velodyne_points": int(len(sk.read_velodyne(p["velodyne"]))) if p["velodyne"].exists() else None,
            "objects": _objects(ko.read_label_2(p["label_2"]), T, p["velodyne"])}


def _summary(info: dict) -> str:
    lines = []
    if "sequence" in info:
        lines.append(f"{info['root']}  sequence {info['sequence']}  frame {info['frame']}"
                     + ("  (zshift undone)" if info["zshift"] else ""))
    else:
        lines.append(f"{info['root']}  KITTI object frame {info['frame']}")
    W, H = info["image_size"]
    lines.append(f"  image_size       {W} x {H}  (cropped to 1220 x 370 top-left)")
    for k in ("occupied", "invalid", "occluded", "fov_voxels", "velodyne_points"):
        if k in info:
            v = info[k]
            lines.append(f"  {k:<16} {'absent' if v is None else v}")
    cc = info.get("class_counts")
    if cc:
        lines.append("  class counts (.label, 256x256x32):")
        for name, n in cc.items():
            if n:
                lines.append(f"    {name:<14} {n:>9}")
    elif "class_counts" in info:
        lines.append("  .label           absent")
    for o in info.get("objects") or []:
        c, s = o["center"], o["size"]
        pts = "no scan" if o["points_inside"] is None else f"{o['points_inside']} points"
        lines.append(f"  {o['type']:<14} centre ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f})  l w h ({s[0]:.2f}, {s[1]:.2f}, "
                     f"{s[2]:.2f})  yaw {o['yaw']:+.2f}  {pts}")
    return "\n".join(lines)


def run(args) -> int:
    if args.root:
        if not args.sequence:
            raise UserError("--root needs --sequence (e.g. --sequence 08)")
        info = inspect_semantic_kitti(args.root, args.sequence, args.frame, zshift=args.zshift)
    else:
        if args.sequence:
            raise UserError("--sequence goes with --root, not --kitti-object")
        info = inspect_kitti_object(args.kitti_object, args.frame)
    print(json.dumps(info) if args.json else _summary(info))
    return 0
