"""Shared helpers of the op tests."""

from __future__ import annotations

import contextlib
import importlib.util

import numpy as np
import pytest
import torch

from mononerd.ops import backends

HAS_TRITON = importlib.util.find_spec("triton") is not None
TRITON_OK = HAS_TRITON and (backends()["triton_interpret"] or torch.cuda.is_available())

FUSED_BACKENDS = [
    "cpp",
    pytest.param("triton", marks=pytest.mark.skipif(not TRITON_OK, reason="triton not runnable")),
]


def device_for(backend: str) -> torch.device:
    if backend == "triton" and torch.cuda.is_available():
        return torch.device("cuda")
    return torch.device("cpu")


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """||a - b|| / ||b|| (0 when both vanish)."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    nb = b.norm().item()
    if nb == 0.0:
        return a.norm().item()
    return (a - b).norm().item() / nb


@contextlib.contextmanager
def bounds_checked_interpreter():
    """Within the block, every load, store and atomic that Triton's CPU interpreter runs
    with its mask true must address an element of one of the launched kernel's tensor
    arguments (inside the strided view, not merely the allocation). The interpreter does
    not check this itself, and on a GPU such an access reads garbage or corrupts memory.
    Raises AssertionError at the end of the block, naming the kernel and the access."""
    from triton.runtime import interpreter as ti

    builder = ti.interpreter_builder
    extents: list[tuple[int, int]] = []
    violations: list[str] = []
    kernel = [""]
    init_args = ti.GridExecutor._init_args_hst

    def init(self, args_dev, kwargs):
        args_hst, kwargs_hst = init_args(self, args_dev, kwargs)
        extents.clear()
        kernel[0] = getattr(self.fn, "__name__", "?")
        for a in [*args_hst, *kwargs_hst.values()]:
            if isinstance(a, torch.Tensor) and a.numel() > 0:  # torch strides are >= 0
                span = sum((n - 1) * st for n, st in zip(a.shape, a.stride())) + 1
                extents.append((a.data_ptr(), a.data_ptr() + span * a.element_size()))
        return args_hst, kwargs_hst

    def check(what, ptrs, mask):
        itemsize = ti._get_np_dtype(ptrs.get_element_ty()).itemsize
        active = np.broadcast_to(np.asarray(mask.data, dtype=bool), ptrs.data.shape)
        addr = ptrs.data[active].astype(np.int64)
        inside = np.zeros(addr.shape, dtype=bool)
        for lo, hi in extents:
            inside |= (addr >= lo) & (addr + itemsize <= hi)
        if not inside.all():
            bad = addr[~inside]
            violations.append(f"{kernel[0]}: {what} of {bad.size} element(s) outside every "
                              f"tensor argument, first at {int(bad[0]):#x}")

    def masked_load(ptrs, mask, other, *rest):
        check("load", ptrs, mask)
        return type(builder).create_masked_load(builder, ptrs, mask, other, *rest)

    def masked_store(ptrs, value, mask, *rest):
        check("store", ptrs, mask)
        return type(builder).create_masked_store(builder, ptrs, value, mask, *rest)

    def atomic_rmw(op, ptr, val, mask, *rest):
        check("atomic", ptr, mask)
        return type(builder).create_atomic_rmw(builder, op, ptr, val, mask, *rest)

    patched = {"create_masked_load": masked_load, "create_masked_store": masked_store,
               "create_atomic_rmw": atomic_rmw}
    saved = {name: builder.__dict__.get(name) for name in patched}  # an enclosing check's
    ti.GridExecutor._init_args_hst = init
    builder.__dict__.update(patched)
    try:
        yield violations
    finally:
        ti.GridExecutor._init_args_hst = init_args
        for name, previous in saved.items():
            if previous is None:
                builder.__dict__.pop(name, None)
            else:
                builder.__dict__[name] = previous
    assert not violations, violations[:5]
