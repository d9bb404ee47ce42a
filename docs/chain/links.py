"""Three links of the chain of the shipped checkpoints (data_samples/checkpoint_{I,III}.pt),
measured on scenes they never saw.  Prints one JSON object.

    python docs/chain/links.py VAL_DATA [N_STREAM]

* stream vs disk: the same N_STREAM (8) scenes of stream seed 99 once as the training stream
  makes them (``SyntheticStream.item``) and once written by make-data's ``write_frame`` and read
  back by ``SemanticKITTIDataset`` (the validation path): depth AbsRel and lite-grid scores of
  both checkpoints on each.  Equal scores: the stream trains on what validation shows.
* depth against priors: the EDD's expected depth (what the lifting reads) and its arg-max bin
  against two priors that know no image: every pixel's median depth over 40 other stream
  scenes (seed 98), and every row's.  AbsRel on 12 scenes of seed 99 at the finest lifting
  scale, pixels with a depth in the bin range (``inference.depth_absrel``'s rule).
* validation vs stream: depth AbsRel, lite scores and candidate recall on the 16 validation
  frames of VAL_DATA (the demo's: ``demo`` writes them to OUT/data; seed 0) and on 16 stream
  scenes: the same figures tell that the stream is no easier than validation."""
import json
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
import torch  # noqa: E402

from ocsop_lite.checkpoint import model_from_checkpoint  # noqa: E402
from ocsop_lite.config import get_config  # noqa: E402
from ocsop_lite.data import dataset as D  # noqa: E402
from ocsop_lite.data import semantic_kitti as sk  # noqa: E402
from ocsop_lite.data.synthetic import stream as S  # noqa: E402
from ocsop_lite.data.synthetic.writer import FrameSpec, write_frame  # noqa: E402
from ocsop_lite.experiments import datasets, detection_summary  # noqa: E402
from ocsop_lite.inference import depth_absrel, evaluate_detection, evaluate_model  # noqa: E402
from ocsop_lite.losses import pool_depth_min  # noqa: E402
from ocsop_lite.model.lifting import depth_bin_centres  # noqa: E402

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
val_data = sys.argv[1]
n_stream = int(sys.argv[2]) if len(sys.argv) > 2 else 8
cfg = get_config("lite")
e = cfg.edd
models = {k: model_from_checkpoint(ROOT / "data_samples" / f"checkpoint_{k}.pt")[:2] for k in ("I", "III")}
collate = D.collate


def scores(model, mcfg, items, recall=False):
    m = evaluate_model(model, items, collate, mcfg, with_detection=False)["all"]
    r = {"absrel": round(depth_absrel(model, items, collate, mcfg)["absrel"], 3),
         **{k: round(m[k], 2) for k in ("iou", "miou", "miou_obj", "miou_bg")}}
    if recall and model.detector is not None:
        r["candidate_recall"] = round(detection_summary(evaluate_detection(model, items, collate, mcfg))["candidate_recall"], 3)
    return r


out = {}
# ---- stream vs disk, the same scenes
streamed = [S.SyntheticStream(cfg, seed=99).item(i) for i in range(max(16, n_stream))]   # made once, sliced below
strm = streamed[:n_stream]
disk = []
with tempfile.TemporaryDirectory() as tmp:
    tmp = Path(tmp)
    for f in range(n_stream):
        seq, cam = S.frame_camera(f)
        sk.write_calib(sk.sequence_dir(tmp / "semantic_kitti", seq) / "calib.txt", cam.calib_txt())
        write_frame(tmp, FrameSpec("train", seq, f"{f:06d}", f"{f:06d}", S.STREAM_INDEX_OFFSET + f), seed=99)
        ds = D.SemanticKITTIDataset(tmp / "semantic_kitti", cfg, split=[seq], frames=[(seq, f"{f:06d}")])
        disk.append(ds[0])
out["stream_vs_disk"] = {k: {"stream": scores(m, c, strm), "disk": scores(m, c, disk)} for k, (m, c) in models.items()}
# ---- depth against priors
prior_items = [S.SyntheticStream(cfg, seed=98, targets=False).item(i) for i in range(40)]
test_items = streamed[:12]
with torch.no_grad():
    hw = tuple(models["I"][0].edd(test_items[0]["img"][None])[0][0].shape[2:])          # finest lifting scale
ref_of = lambda it: pool_depth_min(it["depth"][None], hw)[0]                          # noqa: E731  (h, w)
prior = torch.stack([ref_of(it) for it in prior_items])                                 # (40, h, w)
logp = torch.where((prior >= e.depth_min) & (prior < e.depth_max), prior.clamp(min=1e-3).log(), torch.nan)
pixel_median = torch.nanmedian(logp, dim=0).values.exp()                                # (h, w)
row_median = torch.nanmedian(logp.permute(1, 0, 2).reshape(hw[0], -1), dim=1).values.exp()[:, None].expand(hw)
centres = depth_bin_centres(d_min=e.depth_min, d_max=e.depth_max, num_bins=e.depth_bins, spacing=e.depth_spacing)
acc = {}


def add(name, est, ref):
    ok = (ref >= e.depth_min) & (ref < e.depth_max) & (est > 0) & torch.isfinite(est)
    a = acc.setdefault(name, [0.0, 0])
    a[0] += float(((est - ref).abs() / ref)[ok].sum())
    a[1] += int(ok.sum())


for it in test_items:
    ref = ref_of(it)
    add("prior: each pixel's median depth", pixel_median, ref)
    add("prior: each row's median depth", row_median, ref)
    for k, (m, _) in models.items():
        with torch.no_grad():
            lg = m.edd(it["img"][None])[0][0][0]                                          # (D, h, w)
        add(f"{k}: EDD expected depth", (lg.softmax(0) * centres[:, None, None]).sum(0), ref)
        add(f"{k}: EDD arg-max bin", centres[lg.argmax(0)], ref)
out["depth_vs_priors"] = {k: round(a / n, 3) for k, (a, n) in acc.items()}
# ---- validation vs stream
_, _, val = datasets(cfg, val_data, train=False)
val = [val[i] for i in range(len(val))]
out["validation_vs_stream"] = {k: {"validation": scores(m, c, val, True), "stream": scores(m, c, streamed[:16], True)}
                               for k, (m, c) in models.items()}
print(json.dumps(out, indent=1))
