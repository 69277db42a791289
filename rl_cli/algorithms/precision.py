"""precision=bf16: the networks' matrix products in bfloat16, everything else in float32.

Under ``torch.autocast`` the linear layers and batched matrix products run in bf16 (AMX / AVX512-BF16 units on
CPUs that have them, tensor cores on CUDA) while the master weights, their gradients and the optimiser state stay
fp32. Every network returns fp32, so targets, losses, the min over critics and the temperature are fp32 too.
Acting (one observation per env step, and evaluation) stays fp32: there is nothing to gain there.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from contextlib import AbstractContextManager

import torch


def matmul_precision(device: torch.device, precision: str) -> Callable[[], AbstractContextManager]:
    """A factory of contexts to run network forwards in: bf16 autocast, or nothing for fp32."""
    if precision == "bf16":
        return lambda: torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext


def has_native_bf16(device: torch.device) -> bool:
    """Whether bf16 matrix products run on dedicated units here (otherwise they are emulated, and slower)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    cpu = torch.cpu
    return any(getattr(cpu, probe, lambda: False)() for probe in ("_is_amx_tile_supported",
                                                                   "_is_avx512_bf16_supported"))
