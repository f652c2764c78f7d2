"""Argument validation shared by every op: one clear exception per mistake.

Every message starts with ``<op>: <argument>`` and states what was expected,
so a wrong call fails in Python, before any kernel runs.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch

FLOAT_DTYPES = (torch.float32, torch.float64)


def check_tensor(
    op: str,
    name: str,
    x: object,
    ndim: int,
    shape_doc: str,
    *,
    dtype: Optional[torch.dtype] = None,
    device: Optional[torch.device] = None,
    floating: bool = True,
    like: str = "the other inputs",
) -> torch.Tensor:
    """Check type, rank, dtype and device of one tensor argument. ``like`` names the
    argument that ``dtype`` and ``device`` were taken from (it appears in the message)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{op}: {name} must be a torch.Tensor of shape {shape_doc}, "
                        f"got {type(x).__name__}")
    if x.dim() != ndim:
        raise ValueError(f"{op}: {name} must have shape {shape_doc} ({ndim} dims), "
                         f"got {tuple(x.shape)}")
    if floating and x.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{op}: {name} must be float32 or float64, got {x.dtype}")
    if dtype is not None and x.dtype != dtype:
        raise TypeError(f"{op}: {name} must have dtype {dtype} (like {like}), "
                        f"got {x.dtype}")
    if device is not None and x.device != device:
        raise ValueError(f"{op}: {name} must be on device {device} (like {like}), "
                         f"got {x.device}")
    return x


def check_dims(op: str, name: str, x: torch.Tensor, expected: Sequence[Optional[int]],
               shape_doc: str, source: Optional[str] = None) -> None:
    """Check sizes against ``expected`` (None = any size). ``source`` names the argument
    (and its shape) the expected sizes come from, so a mismatch names both."""
    for i, (got, want) in enumerate(zip(x.shape, expected)):
        if want is not None and got != want:
            frm = f", sizes taken from {source}" if source else ""
            raise ValueError(f"{op}: {name} must have shape {shape_doc}{frm}; dimension {i} "
                             f"is {got}, expected {want} (got shape {tuple(x.shape)})")


def unit_last_stride(x: torch.Tensor) -> torch.Tensor:
    """Return ``x`` unchanged if its last axis has unit stride, else a contiguous copy.

    Expanded (stride-0) leading axes are kept as they are: no copy.
    """
    if x.shape[-1] <= 1 or x.stride(-1) == 1:
        return x
    return x.contiguous()
