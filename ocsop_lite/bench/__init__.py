"""The benchmark (issue 8): speed, memory and the distance to the machine's own limits, of
the model ``build_model`` builds, the one that trains.

    python -m ocsop_lite bench [--preset lite|full] [--device cpu|cuda] [--json OUT]
                               [--quick] [--skip-full] [--threads N] [--bf16]
    result = run_benchmark(preset="lite", device="cpu", quick=True, skip_full=True)

Files: ``measure.py`` (the one timer, FLOP / byte counting, peak memory, machine ceilings),
``workload.py`` (the model, its batch, the fixed box candidates, the probe that times the
model's parts inside its own forward), ``references.py`` (the slow, obvious alternatives,
and the shapely rotated-box IoU the tests use), ``run.py`` (``run_benchmark`` and its
sections), ``tables.py`` (targets, verdicts, summary, Markdown).  Two measurements that need a
fresh process per case run on their own: ``threads.py`` (thread policies beside busy processes,
``python -m ocsop_lite.bench.threads``) and ``pipeline.py`` (training-step time with and without
the data pipeline, ``python -m ocsop_lite.bench.pipeline``).

What is measured, all in the same process and run (so ratios compare like with like):

* ``forward_ms``: per stage (``edd``, ``lifting``, ``unet``, ``detector``, ``nms``,
  ``fusion``: the model's parts, see ``workload.py``) on the inputs the model passed them,
  and ``total`` = ``model(batch, stage=3)`` (batch 1, 20 boxes reach the fusion), in eval
  mode without autograd. Warm: ``warmup`` untimed calls first, then the median of
  ``reps`` calls; on CUDA every call ends with ``torch.cuda.synchronize``.
  ``forward_total_breakdown_ms``: each part's share of one whole forward.
* ``train_step_ms``: per stage, forward + backward + AdamW step of that part alone (its
  inputs require grad, as they do inside the model); ``nms`` has no backward (its time is
  its forward). ``total`` is one optimiser step of training stage 3, which runs every
  stage (the paper's "full" step: EDD, lifting, frozen detector, NMS, fusion, U-Net, SSC +
  depth losses). ``train_stage_ms`` has one step of each training stage 1 / 2 / 3 as
  ``training.train_stage`` takes it (``configure_stage``, the model's forward,
  ``stage_loss``, backward, gradient clipping, AdamW) and their sum; ``samples_per_s`` =
  batch / step time.
* ``model_forward_ms``: ``model(batch, stage=3)`` with the untrained detector's own
  candidates (``model_forward_kept_boxes`` of them reached the fusion).
* ``gflops``: FLOPs of each stage from ``torch.utils.flop_counter.FlopCounterMode`` (it
  counts matmuls and convolutions, not element-wise ops or ``grid_sample``: lifting, NMS
  and the attention sampling are memory-bound and show ~0) and achieved GFLOP/s.
* ``machine``: ceilings measured in the same run: a large float32 matmul, a large 3x3x3
  Conv3d (GFLOP/s) and a large tensor copy (GB/s, read + write bytes). ``ratios.to_floor``
  is, per stage, time / floor with floor = max(FLOPs / best compute ceiling, bytes /
  copy bandwidth); "bytes" sums the sizes of the inputs and outputs of every aten op the
  stage dispatches (views excluded), i.e. traffic with no cache reuse: an upper bound on
  what must move, so the floor is generous to memory-bound stages.
* ``compute_floor``: what the model's FLOPs alone cost at the run's conv3d ceiling: the
  whole forward (``gflops.count.total``) and one stage-3 step (forward + backward, counted
  on one more step after the timed ones) divided by the ceiling, and the share of the
  ceiling issue 13's 40 ms forward / 125 ms step targets need for these FLOPs
  (``ceiling_share_needed``; above 1, only a model with fewer FLOPs can meet them).
* ``ratios.speedup``: the package's vectorised paths against its slow references and the
  obvious alternatives, same inputs, same run: soft lifting (gather) vs the scatter loop,
  deformable attention vs its loop reference, rotated IoU vs shapely (pair loop, and
  shapely 2's vectorised ufuncs), NMS vs a Python-loop NMS (pairwise IoU calls, and
  shapely polygons). Every pair is also checked for agreement (``checks``).
* ``parameters_m`` (per setting, millions), ``main_branch`` (the model's stage-1 forward:
  EDD + lifting + U-Net, time, FLOPs, GFLOP/s; formerly ``benchmarks/main_branch.py``)
  and ``object_branch`` (head, head + decode + NMS, fusion I and setting II's
  concatenation fusion on the same 20 boxes; formerly ``benchmarks/bench_object_branch.py``).
* ``scaling``: total forward at grid scales 4, 2, 1; rotated IoU (N x N) and NMS (N
  candidates) against N, at street density and piled up (every pair clipped; N = 1000
  once, the worst case, outside ``--quick``).
* ``full``: the full preset's forward (time, peak memory, each part's share).
* ``synthetic_frame_ms``: one full-resolution synthetic frame by ``generate_frame``
  (``synthetic_frame_parts_ms``: the generator's own split of it); ``synthetic_frame_lite_ms``
  (``_parts_ms``): one lite training item of the stream (``stream.render_item``), the medians of
  frames 1-5; ``synthetic_frame_lite_vs_step`` (lite preset): issue 12's ratio in five adjacent
  pairs, a stage-3 step and then a lite frame, back to back (``run.frame_step_pairs``), whose
  median ratio is the target's figure.
* ``peak_mem_mb``: CPU: peak RSS *increase* over the RSS before the call, per stage, by
  resetting the kernel's high-water mark (``/proc/self/clear_refs`` = 5, then ``VmHWM`` of
  ``/proc/self/status``; freed heap is returned first with ``malloc_trim``), plus the
  process high-water mark ``ru_maxrss``; CUDA: ``max_memory_allocated`` above the
  allocation before the call.
* ``targets``: the issue's targets (and those other issues asked for) with the measured
  value, met or not, and by how much they are missed; ``load`` is ``os.getloadavg()``
  before and after, so a reader can tell whether the machine was quiet.

We chose (the issue leaves it open): the model is ``build_model(cfg, "I")`` and nothing
else: the stages are its parts, timed through its own methods; the untrained detector's
candidates are replaced by a fixed street set by a forward hook (``workload.py`` says how
and why); from the CLI, threads follow the package's rule (``ocsop_lite/threads.py``: the lite
preset on one thread) unless ``--threads``, and the ``full`` block of a lite run takes every free
CPU; ``run_benchmark`` called directly keeps the process's count unless ``threads`` (the
issue's targets are for 2 cores).
"""
from .measure import count_work, peak_mem, time_ms
from .references import nms_python_loop, shapely_iou
from .run import run_benchmark
from .tables import TARGETS, markdown, summary_lines
from .workload import STAGES, Workload, random_boxes, street_candidates

__all__ = ["STAGES", "TARGETS", "Workload", "count_work", "markdown", "nms_python_loop", "peak_mem", "random_boxes",
           "run_benchmark", "shapely_iou", "street_candidates", "summary_lines", "time_ms"]
