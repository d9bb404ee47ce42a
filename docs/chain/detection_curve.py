"""What more detection training buys: setting I's shipped checkpoint (stage 3 done) goes on
with stage 2 (backbone + detection head, the detection loss) at a constant learning rate, in
chunks of CHUNK steps, each chunk on a fresh slice of the stream (stream seed FIRST + chunk,
scenes the checkpoint never saw; each scene twice, one worker); candidate recall and BEV AP of
the validation frames of VAL_DATA after each chunk.  One JSON line per evaluation, to OUT.

    python docs/chain/detection_curve.py VAL_DATA CHUNK N_CHUNKS LR FIRST OUT.jsonl"""
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
import torch  # noqa: E402

from ocsop_lite.checkpoint import model_from_checkpoint  # noqa: E402
from ocsop_lite.config import override  # noqa: E402
from ocsop_lite.data.dataset import collate  # noqa: E402
from ocsop_lite.data.synthetic.stream import streaming_datasets  # noqa: E402
from ocsop_lite.experiments import datasets, detection_summary  # noqa: E402
from ocsop_lite.inference import evaluate_detection  # noqa: E402
from ocsop_lite.io_utils import atomic_write_text  # noqa: E402
from ocsop_lite.training import train_stage  # noqa: E402

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
val_data, chunk, n_chunks, lr, first, out = (sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]),
                                             int(sys.argv[5]), sys.argv[6])
model, cfg, _ = model_from_checkpoint(ROOT / "data_samples" / "checkpoint_I.pt")
cfg = override(override(override(cfg, "train.schedule", "constant"), "train.lr", lr), "train.num_workers", 1)
_, _, val = datasets(cfg, val_data, train=False)
val = [val[i] for i in range(len(val))]


def evaluate(step, seconds):
    s = detection_summary(evaluate_detection(model, val, collate, cfg))
    rec = dict(first_stream_seed=first, lr=lr, extra_stage2_steps=step, train_s=round(seconds, 1),
               candidate_recall=round(s["candidate_recall"], 3), car_bev_ap_loose=round(s["car_bev_ap_loose"], 2),
               bev_map_loose=round(s["bev_map_loose"], 2))
    print(json.dumps(rec), flush=True)
    old = open(out).read() if os.path.exists(out) else ""
    atomic_write_text(out, old + json.dumps(rec) + "\n")


evaluate(0, 0.0)
total = 0.0
for c in range(n_chunks):
    cfg_c = override(cfg, "train.seed", first + c)
    _, det = streaming_datasets(cfg_c, first + c, reuse=cfg.train.stream_reuse)
    t0 = time.time()
    with tempfile.TemporaryDirectory() as d:
        train_stage(model, det, collate, cfg_c, setting="I", stage=2, steps=chunk, out_dir=d,
                    device=torch.device("cpu"), progress=False)
    total += time.time() - t0
    evaluate((c + 1) * chunk, total)
