"""Why the validation frames' depth AbsRel (0.53 for checkpoint I) is worse than the stream's
(0.34) when every other score agrees (chain.md, section 1).  Prints one JSON object.

    python docs/chain/val_depth.py VAL_DATA [N_STREAM [MAKE_DATA_SEED]]

For the shipped checkpoints (data_samples/checkpoint_{I,III}.pt), on the 16 validation frames of
VAL_DATA (the demo's, seed 0) and on N_STREAM (16) scenes of stream seed 99, with
``inference.depth_absrel``'s rule (the EDD's expected depth at its finest lifting scale against
the depth min-pooled to that size, pixels with a depth in [depth_min, depth_max)):

* per frame: AbsRel, its pixel count (the pooled AbsRel is the pixel-weighted mean) and the share
  of those pixels nearer than 5 m;
* per depth band (2-5, 5-10, 10-20, 20-52 m): share of the pixels, AbsRel, mean signed
  relative error (d_hat - d) / d;
* ``reweighted``: the stream's per-band AbsRel weighted with validation's band shares, i.e. what
  validation would score if only its depth distribution differed from the stream's;
* ``near_classes``: the first 4 validation scenes of make-data seed MAKE_DATA_SEED (0, the
  demo's) regenerated at full size (``frame.generate_frame``): per scene, the share of its
  depth pixels nearer than 5 m and what they show (primitive class, or ground)."""
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
import numpy as np  # noqa: E402
import torch  # noqa: E402

from ocsop_lite.checkpoint import model_from_checkpoint  # noqa: E402
from ocsop_lite.config import get_config  # noqa: E402
from ocsop_lite.data import dataset as D  # noqa: E402
from ocsop_lite.classes import CLASS_NAMES  # noqa: E402
from ocsop_lite.data.synthetic import stream as S  # noqa: E402
from ocsop_lite.data.synthetic.cameras import camera_for_sequence  # noqa: E402
from ocsop_lite.data.synthetic.frame import generate_frame  # noqa: E402
from ocsop_lite.data.synthetic.writer import VAL_INDEX_OFFSET, VAL_SEQUENCE  # noqa: E402
from ocsop_lite.experiments import datasets  # noqa: E402
from ocsop_lite.inference import depth_absrel, depth_estimate  # noqa: E402

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
val_data = sys.argv[1]
n_stream = int(sys.argv[2]) if len(sys.argv) > 2 else 16
make_data_seed = int(sys.argv[3]) if len(sys.argv) > 3 else 0
BANDS = ((2.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 52.0))


def pixels(model, cfg, item):
    """(estimate, reference) of the pixels that count (1-D tensors): ``depth_estimate``, the
    readout ``depth_absrel`` pools."""
    est, ref, ok, _ = depth_estimate(model, D.collate([item]), cfg)                     # (1, h, w) each
    return est[ok], ref[ok]


def summary(model, cfg, items):
    per_frame, E, R = [], [], []
    for it in items:
        est, ref = pixels(model, cfg, it)
        per_frame.append({"frame": it["meta"]["frame"], "n": int(ref.numel()),
                          "absrel": round(float(((est - ref).abs() / ref).mean()), 3),
                          "share_below_5m": round(float((ref < 5.0).float().mean()), 3)})
        E.append(est)
        R.append(ref)
    est, ref = torch.cat(E), torch.cat(R)
    rel = (est - ref) / ref
    bands = []
    for lo, hi in BANDS:
        m = (ref >= lo) & (ref < hi)
        bands.append({"band_m": [lo, hi], "share": round(float(m.float().mean()), 3),
                      "absrel": round(float(rel[m].abs().mean()), 3) if m.any() else None,
                      "signed": round(float(rel[m].mean()), 3) if m.any() else None})
    return {"absrel": round(float(rel.abs().mean()), 3), "n_pixels": int(ref.numel()),
            "median_depth_m": round(float(ref.median()), 2), "bands": bands, "per_frame": per_frame}


cfg = get_config("lite")
_, _, val = datasets(cfg, val_data, train=False)
val_items = [val[i] for i in range(len(val))]
stream_items = [S.SyntheticStream(cfg, seed=99).item(i) for i in range(n_stream)]
out = {}
for k in ("I", "III"):
    model, mcfg = model_from_checkpoint(ROOT / "data_samples" / f"checkpoint_{k}.pt")[:2]
    model.eval()
    v, s = summary(model, mcfg, val_items), summary(model, mcfg, stream_items)
    check = depth_absrel(model, val_items, D.collate, mcfg)["absrel"]                     # the package's figure
    assert abs(check - v["absrel"]) < 1e-3, (check, v["absrel"])
    rew = sum(vb["share"] * sb["absrel"] for vb, sb in zip(v["bands"], s["bands"]) if sb["absrel"] is not None)
    out[k] = {"validation": v, "stream": s, "reweighted": round(rew, 3)}
near = []
for j in range(4):
    f = generate_frame(make_data_seed, VAL_INDEX_OFFSET + j, camera_for_sequence(VAL_SEQUENCE))
    d, pid = f["depth"], f["pid"]                                                       # (H, W) full size
    m = (d > 0) & (d < 5.0)
    cls = np.where(pid[m] >= 0, f["scene"].prims.cls[np.maximum(pid[m], 0)], -1)
    names, counts = np.unique(cls, return_counts=True)
    near.append({"val_frame": j, "share_below_5m": round(float(m.sum() / max((d > 0).sum(), 1)), 3),
                 "pixels": {("ground" if c < 0 else CLASS_NAMES[c]): int(n) for c, n in zip(names, counts)}})
out["near_classes"] = {"make_data_seed": make_data_seed, "frames": near}
print(json.dumps(out, indent=1))
