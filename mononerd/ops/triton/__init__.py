"""Triton GPU kernels (optional: imported only when the triton backend is used).

Helpers shared by the kernel modules: :func:`device_guard` (launch on the tensors'
device, not the current one) and :func:`constant` (small read-only parameter tensors
uploaded once per value and device, so a training step makes no host-to-device copy for
them and can be captured in a CUDA graph).
"""

from __future__ import annotations

import contextlib
import functools
from typing import Sequence

import torch

__all__ = ["constant", "device_guard"]


def device_guard(t: torch.Tensor):
    """``torch.cuda.device(t.device)`` for a CUDA tensor (Triton launches on the current
    device), a no-op context otherwise."""
    if t.device.type == "cuda":
        return torch.cuda.device(t.device)
    return contextlib.nullcontext()


def constant(values: Sequence[float], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A 1-D tensor of ``values`` on ``device``, created once per (values, dtype, device)
    and then reused (the kernels only read it; the least recently used of more than
    256 are dropped)."""
    return _constant(tuple(float(v) for v in values), dtype, torch.device(device))


@functools.lru_cache(maxsize=256)
def _constant(values: tuple[float, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return torch.tensor(values, dtype=dtype, device=device)
