"""Stage 1 (the shared SSC + depth training of every arm) under one changed knob: depth AbsRel
and lite-grid scores on held-out streamed scenes.  One JSON line per run, appended to OUT.

    python docs/chain/stage1_knobs.py VARIANT SEED STEPS OUT.jsonl
    VARIANT: "base", or comma-separated KEY=VALUE config overrides (e.g. train.lr=0.002)

Setting III's model of ``build_model(cfg, "III", seed=SEED)`` (stage 1 trains the EDD and the
U-Net, the same modules and weights for every setting), trained ``STEPS`` steps on the seed's
stream (``streaming_datasets``, the demo's rule: each scene twice, one worker), then scored on
the first NVAL (12) frames of stream seed 99, which no training stream of seeds 0-98 shows."""
import json
import os
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
import torch  # noqa: E402

from ocsop_lite.config import get_config, override  # noqa: E402
from ocsop_lite.data.dataset import collate  # noqa: E402
from ocsop_lite.data.synthetic.stream import SyntheticStream, streaming_datasets  # noqa: E402
from ocsop_lite.inference import depth_absrel, evaluate_model  # noqa: E402
from ocsop_lite.io_utils import atomic_write_text  # noqa: E402
from ocsop_lite.model.ocsop import build_model  # noqa: E402
from ocsop_lite.training import train_stage  # noqa: E402

torch.set_num_threads(1)


def append_jsonl(path, record):
    """Add one JSON line to ``path``, written whole (temp file + rename)."""
    old = open(path).read() if os.path.exists(path) else ""
    atomic_write_text(path, old + json.dumps(record) + "\n")


variant, seed, steps, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
cfg = override(get_config("lite"), "train.num_workers", 1)
for kv in variant.split(","):
    if kv != "base":
        k, v = kv.split("=")
        cfg = override(cfg, k, v)
cfg = override(cfg, "train.steps", (steps, cfg.train.steps[1], cfg.train.steps[2]))
held_out = SyntheticStream(cfg, seed=99)
val = [held_out.item(i) for i in range(int(os.environ.get("NVAL", "12")))]
model = build_model(cfg, "III", seed=seed)
ssc, _ = streaming_datasets(cfg, seed, reuse=cfg.train.stream_reuse)
t = time.time()
with tempfile.TemporaryDirectory() as d:
    r = train_stage(model, ssc, collate, cfg, setting="III", stage=1, steps=steps, out_dir=d,
                    device=torch.device("cpu"), progress=False)
train_s = time.time() - t
dep = depth_absrel(model, val, collate, cfg)
m = evaluate_model(model, val, collate, cfg, with_detection=False)["all"]
last = {k: round(sum(h[k] for h in r.history[-5:]) / 5, 3) for k in r.history[-1] if isinstance(r.history[-1][k], float)}
res = dict(variant=variant, seed=seed, steps=steps, train_s=round(train_s, 1), absrel=round(dep["absrel"], 4),
           iou=round(m["iou"], 2), miou=round(m["miou"], 2), train_loss_last5=last)
print(json.dumps(res))
append_jsonl(out, res)
