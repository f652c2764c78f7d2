"""Backend discovery and the small plumbing every op shares.

- ``backends()`` says what can run here: the compiled C++ module (and which
  instruction set it uses), Triton, CUDA.
- ``resolve_backend`` turns ``backend="auto"`` into a concrete one and checks
  that an explicit choice can run on the given device.
- ``as_array`` hands a CPU tensor to the C++ kernels as a zero-copy NumPy view.
"""

from __future__ import annotations

import importlib.util
import os
from typing import Any

import numpy as np
import torch

ISAS = ("auto", "avx2", "avx512")


def _load_cpp() -> tuple[Any, Any, str | None]:
    """The C++ module to use, the baseline module, and the load error if any.

    On x86-64 the kernels are built twice (see setup.py): ``mononerd._C`` for
    the portable baseline and ``mononerd._C_avx512``. The AVX-512 module is
    used when it was built and the baseline module reports that this CPU and
    OS support it, unless ``MONONERD_ISA=avx2`` asks for the baseline.
    """
    choice = os.environ.get("MONONERD_ISA", "auto").strip().lower() or "auto"
    if choice not in ISAS:
        raise ImportError(f"MONONERD_ISA must be one of {ISAS}, got {choice!r}")
    try:
        from mononerd import _C as base  # type: ignore[attr-defined]
    except ImportError as exc:  # pragma: no cover - depends on the build
        return None, None, str(exc)
    if base.isa == "avx512":  # MONONERD_NATIVE=1 on an AVX-512 machine: one module
        return base, base, None
    if choice == "avx2" or not base.cpu_has_avx512():
        if choice == "avx512":
            raise ImportError("MONONERD_ISA=avx512: this CPU or OS lacks AVX-512 F/VL/DQ/BW")
        return base, base, None
    try:
        from mononerd import _C_avx512 as wide  # type: ignore[attr-defined]
    except ImportError:
        if choice == "avx512":
            raise
        return base, base, None  # not built: the compiler could not (it is optional)
    return wide, base, None


_C, _C_BASE, _C_ERROR = _load_cpp()

BACKENDS = ("auto", "torch", "cpp", "triton")


def triton_interpret() -> bool:
    """True when Triton kernels run in the interpreter (``TRITON_INTERPRET=1``)."""
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


def value_checks(device: torch.device) -> bool:
    """Whether the ops check the values of their inputs (sorted ``t``, ``beta >=
    BETA_MIN``, no negative density, ...) on ``device``. Such a check reads the data and
    waits for it on the host, so it runs on CPU tensors and, on an accelerator, only with
    ``MONONERD_CHECK_VALUES=1`` (a training step on the GPU then has no host sync and can
    be captured in a CUDA graph); never while ``torch.compile`` traces (no values then)."""
    if device.type == "meta" or torch.compiler.is_compiling():
        return False
    return device.type == "cpu" or os.environ.get("MONONERD_CHECK_VALUES", "0") == "1"


def triton_available() -> bool:
    return importlib.util.find_spec("triton") is not None


def backends() -> dict[str, Any]:
    """What this installation can run.

    Returns a dict with ``cpp`` (the compiled CPU module imports), ``cpp_isa``
    (the instruction set of the module in use: "avx512", "avx2", "neon" or
    "generic"), ``cpp_debug`` (it was built with bounds checks), ``triton`` (Triton importable),
    ``triton_interpret`` (kernels run on the CPU interpreter), ``cuda`` (a CUDA
    device is visible), ``torch`` (version) and, if the C++ module failed to
    load, ``cpp_error``.
    """
    info: dict[str, Any] = {
        "torch": torch.__version__,
        "cpp": _C is not None,
        "cpp_isa": getattr(_C, "isa", None),
        "cpp_debug": bool(getattr(_C, "debug", False)) if _C is not None else False,
        "triton": triton_available(),
        "triton_interpret": triton_interpret(),
        "cuda": torch.cuda.is_available(),
        "num_threads": torch.get_num_threads(),
    }
    if _C_ERROR is not None:
        info["cpp_error"] = _C_ERROR
    return info


def resolve_backend(backend: str, device: torch.device, op: str) -> str:
    """Pick the backend for ``op`` on ``device`` ("auto": cpp on CPU, triton on CUDA)."""
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"{op}: backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        if device.type == "cpu" and _C is not None:
            return "cpp"
        if device.type == "cuda" and triton_available():
            return "triton"
        return "torch"
    if backend == "cpp":
        if _C is None:
            raise RuntimeError(f"{op}: the C++ extension is not built ({_C_ERROR})")
        if device.type != "cpu":
            raise ValueError(f"{op}: backend 'cpp' needs CPU tensors, got device {device}")
    if backend == "triton":
        if not triton_available():
            raise RuntimeError(f"{op}: backend 'triton' needs the triton package")
        if device.type != "cuda" and not triton_interpret():
            raise ValueError(
                f"{op}: backend 'triton' needs CUDA tensors (or TRITON_INTERPRET=1 for CPU "
                f"tensors), got device {device}"
            )
    return backend


def ext() -> Any:
    """The compiled module in use; raises if it is missing."""
    if _C is None:
        raise RuntimeError(f"mononerd._C is not built: {_C_ERROR}")
    return _C


def cpp_modules() -> dict[str, Any]:
    """Every loadable build of the kernels on this machine, by instruction set."""
    mods: dict[str, Any] = {}
    for m in (_C_BASE, _C):
        if m is not None:
            mods[m.isa] = m
    if _C_BASE is not None and "avx512" not in mods and _C_BASE.cpu_has_avx512():
        try:
            from mononerd import _C_avx512  # type: ignore[attr-defined]

            mods["avx512"] = _C_avx512
        except ImportError:
            pass
    return mods


def as_array(x: torch.Tensor | None) -> np.ndarray | None:
    """Zero-copy NumPy view of a CPU tensor (None stays None)."""
    if x is None:
        return None
    return x.detach().numpy()


def num_threads() -> int:
    return torch.get_num_threads()
