"""How far setting IV's depth estimate moves the objects: on the validation frames, the estimate
(``OCSOP.external_depth``: the rendered depth through ``lifting.noisy_depth`` with the preset's
parameters, seeded per frame, as the "visible_estimate" detector input and the estimate lifting
read it) against the rendered depth, on the pixels that back-project into a ground-truth box
(grown by 0.1 m) and on the rest; and per object (at least 5 such pixels), the median signed
error of its pixels, i.e. how far its visible surface moves along the rays, by distance.
Prints one JSON object.

    python docs/chain/estimate_shift.py DATA     # DATA: the ablation's validation frames

The detector counts a candidate within 1 m of an object's centre (``det.pos_radius``): a surface
moved by more than that is a surface the head would have to find elsewhere."""
import json
import math
import statistics as st
import sys

import torch

from ocsop_lite.config import get_config
from ocsop_lite.data.dataset import collate
from ocsop_lite.experiments import datasets
from ocsop_lite.model.lifting import backproject_depth
from ocsop_lite.model.ocsop import build_model

BANDS = ((0, 10), (10, 20), (20, 30), (30, 60))


def main(data):
    cfg = get_config("lite")
    _, _, val = datasets(cfg, data, train=False)
    iv = build_model(cfg, "IV")
    pixels, objects = {"object": [], "other": []}, []
    for i in range(len(val)):
        b = collate([val[i]])
        depth = b["depth"].reshape(-1)                                                    # (H * W,)
        est = iv.external_depth(b).reshape(-1)                                            # (H * W,)
        pts = backproject_depth(b["depth"], K=b["K"], T_velo_2_cam=b["T_velo_2_cam"], img_w=cfg.image.crop_w,
                                img_h=cfg.image.crop_h)[0]                                # (H * W, 3) LiDAR frame
        valid = depth > 0
        inside = torch.zeros_like(valid)
        for box in b["boxes"][0]:
            x, y, z, l, w, h, yaw = (float(v) for v in box)
            c, s = math.cos(yaw), math.sin(yaw)
            dx, dy = pts[:, 0] - x, pts[:, 1] - y
            u, v = c * dx + s * dy, -s * dx + c * dy                                      # box frame
            this = valid & (u.abs() <= l / 2 + 0.1) & (v.abs() <= w / 2 + 0.1) & ((pts[:, 2] - z).abs() <= h / 2 + 0.1)
            inside |= this
            if int(this.sum()) >= 5:
                objects.append((math.hypot(x, y), float((est[this] - depth[this]).median())))
        for name, m in (("object", inside), ("other", valid & ~inside)):
            pixels[name].append(torch.stack([depth[m], est[m]], 1))
    out = {"frames": len(val), "pixels": {}, "objects_by_distance": {}}
    for name, parts in pixels.items():
        d, e = torch.cat(parts).unbind(1)
        err = (e - d).abs()
        out["pixels"][name] = {"n": int(d.numel()), "absrel": round(float((err / d).mean()), 4),
                               "median_abs_error_m": round(float(err.median()), 3),
                               "median_depth_m": round(float(d.median()), 2),
                               "share_error_over_1m": round(float((err > 1.0).float().mean()), 3)}
    for lo, hi in BANDS:
        sel = [abs(shift) for dist, shift in objects if lo <= dist < hi]
        if sel:
            out["objects_by_distance"][f"{lo}-{hi} m"] = {"n": len(sel), "median_abs_shift_m": round(st.median(sel), 2),
                                                          "share_shift_over_1m": round(sum(x > 1 for x in sel) / len(sel), 2)}
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1]), indent=1))
