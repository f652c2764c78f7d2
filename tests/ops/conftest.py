"""Every Triton kernel the op tests run in the CPU interpreter is bounds-checked: each
load, store and atomic with its mask true must fall inside a tensor argument of the
launch (op_testing.bounds_checked_interpreter). On a GPU the kernels run as compiled."""

from __future__ import annotations

import contextlib
import os

import pytest
from op_testing import HAS_TRITON, bounds_checked_interpreter


@pytest.fixture(autouse=True)
def _triton_bounds_check():
    interpreting = HAS_TRITON and os.environ.get("TRITON_INTERPRET") == "1"
    with bounds_checked_interpreter() if interpreting else contextlib.nullcontext():
        yield
