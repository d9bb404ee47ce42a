"""Runtime helpers every layer above the foundations needs: the device, moving a batch onto it,
seeding, the bare model inside a DDP wrapper, and bf16 autocast. torch, numpy and the
standard library only."""
from __future__ import annotations

import random

import numpy as np
import torch

from .errors import UserError


def resolve_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {name}: CUDA is not available on this machine")
    return torch.device(name)


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The bare model inside a DistributedDataParallel wrapper (or the model itself)."""
    return model.module if hasattr(model, "module") else model


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def move_batch(batch: dict, device: torch.device) -> dict:
    out = {}
    for k, v in batch.items():
        if torch.is_tensor(v):
            out[k] = v.to(device, non_blocking=True)
        elif isinstance(v, list) and v and torch.is_tensor(v[0]):
            out[k] = [t.to(device) for t in v]
        else:
            out[k] = v
    return out


def cpu_has_bf16() -> bool:
    """True where the CPU computes bf16 in hardware (AMX or AVX-512-BF16, from /proc/cpuinfo)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = f.read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def autocast(device: torch.device, bf16: bool | None = None):
    """The autocast context of training and inference.

    ``bf16=None`` (the default): bf16 on CUDA, float32 on a CPU; ``True``: bf16 autocast on
    either (refused on a CPU without AMX / AVX-512-BF16, where it would be emulated and slow);
    ``False``: float32. docs/benchmarks.md ("bf16 autocast") has the measured speed of both and
    one demo (seed 0) in each: its metrics moved inside the seed spread and a training step got
    no faster, so training's default stays float32.
    """
    device = torch.device(device)
    enabled = device.type == "cuda" if bf16 is None else bool(bf16)
    if enabled and device.type == "cpu" and not cpu_has_bf16():
        raise UserError("bf16 autocast on this CPU would be emulated (no AMX / AVX-512-BF16): use float32")
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=enabled)
