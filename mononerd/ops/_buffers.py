"""A cache of large CPU buffers for the outputs and gradients of the fused ops.

A fresh tensor of hundreds of MB costs the kernel's first touch of every page (the OS
zeroes it: on the 2-core VM of the README tables, about 30-50 ms per 224 MB, and up to
ten times that while the OS compacts memory for huge pages), more than the
``frustum_to_voxel`` kernels spend computing it. A training loop allocates the op's
output and input gradients anew in every step; this cache hands back a buffer of the
same size that no tensor uses any more, so that only the first step pays for fresh
pages.

Rules:

* Only CPU buffers of at least :data:`MIN_BYTES`; smaller ones come from
  ``torch.empty``. The cache is bypassed while ``torch.compile`` traces.
* A buffer is reused only when no tensor refers to it (not the returned tensor, nor a
  view, nor a tensor autograd saved): its NumPy base has no other reference.
* At most :data:`MAX_FREE` unused buffers are kept (the least recently used go first),
  so the memory held between two steps is at most what one step uses.
* ``MONONERD_BUFFER_CACHE=0`` turns it off; :func:`release_buffers` frees what it holds.
"""

from __future__ import annotations

import math
import os
import sys
import threading
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

MIN_BYTES = 16 << 20  # smaller buffers: torch.empty
MAX_FREE = 4          # unused buffers kept
_ALIGN = 4096

_lock = threading.Lock()
_buffers: list[np.ndarray] = []  # page-aligned uint8 arrays, least recently used first


def enabled() -> bool:
    """Whether the ops take their large CPU outputs from the cache."""
    return os.environ.get("MONONERD_BUFFER_CACHE", "1").strip().lower() not in ("0", "false",
                                                                               "no", "off")


def _unused(buf: np.ndarray) -> bool:
    """Called as ``_unused(_buffers[i])``: the references then are the list's, this
    parameter and getrefcount's argument; a tensor made from the buffer (with all its
    views) holds one more."""
    return sys.getrefcount(buf) <= 3


def _take(nbytes: int) -> np.ndarray:
    with _lock:
        unused = [i for i in range(len(_buffers)) if _unused(_buffers[i])]
        for i in unused:
            if _buffers[i].nbytes == nbytes:
                _buffers.append(_buffers.pop(i))  # most recently used last
                return _buffers[-1]
        # a new one; first drop the least recently used unused ones beyond MAX_FREE - 1
        for i in reversed(unused[:max(0, len(unused) - (MAX_FREE - 1))]):
            del _buffers[i]
        # torch's allocator (NumPy's would ask for huge pages, which can stall the
        # first touch for seconds while the OS compacts memory); the NumPy view is
        # what the returned tensors hold a reference to
        raw = torch.empty(nbytes + _ALIGN, dtype=torch.uint8).numpy()
        off = (-raw.ctypes.data) % _ALIGN
        _buffers.append(raw[off:off + nbytes])
        return _buffers[-1]


def empty(shape: Sequence[int], dtype: torch.dtype,
          memory_format: torch.memory_format = torch.contiguous_format) -> Tensor:
    """Like ``torch.empty(shape, dtype=dtype, memory_format=memory_format)`` on the CPU
    (uninitialised values), from the cache when the tensor has at least MIN_BYTES.

    memory_format: ``torch.contiguous_format`` or (5-D) ``torch.channels_last_3d``.
    """
    shape = tuple(int(s) for s in shape)
    if memory_format not in (torch.contiguous_format, torch.channels_last_3d):
        raise ValueError(f"empty: memory_format {memory_format} is not supported")
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes < MIN_BYTES or not enabled() or torch.compiler.is_compiling():
        return torch.empty(shape, dtype=dtype, memory_format=memory_format)
    flat = torch.from_numpy(_take(nbytes)).view(dtype)
    if memory_format == torch.channels_last_3d:
        B, C, D, H, W = shape
        return flat.view(B, D, H, W, C).permute(0, 4, 1, 2, 3)
    return flat.view(shape)


def held_bytes() -> tuple[int, int]:
    """(bytes of all cached buffers, bytes of those no tensor uses)."""
    with _lock:
        return (sum(b.nbytes for b in _buffers),
                sum(_buffers[i].nbytes for i in range(len(_buffers)) if _unused(_buffers[i])))


def release_buffers() -> None:
    """Drop the cache's references: unused buffers are freed now, used ones when their
    tensors go."""
    with _lock:
        _buffers.clear()
