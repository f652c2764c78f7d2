"""The Triton kernels compiled for an H100 (sm_90) without a GPU
(:mod:`mononerd.benchmarks.triton_compile`, run in a subprocess without
``TRITON_INTERPRET``): the properties issue 13 asks of the compiled code, checked on every
run of the suite. Compile-only; nothing runs on a GPU."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("triton") is None,
                                reason="needs triton")


@pytest.fixture(scope="module")
def reports():
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    out = subprocess.run([sys.executable, "-m", "mononerd.benchmarks.triton_compile", "--json"],
                         env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return {(r["case"], r["kernel"]): r for r in json.loads(out.stdout.splitlines()[-1])}


def test_every_kernel_compiles_for_sm90(reports):
    kernels = {k for _, k in reports}
    assert {"fs_fwd_kernel", "fs_bwd_kernel", "vr_fwd_kernel", "vr_bwd_kernel"} <= kernels
    assert all(r["registers"] > 0 for r in reports.values())


def test_frustum_backward_atomics_are_relaxed(reports):
    """Default ``tl.atomic_add`` semantics (acq_rel) put a memory barrier around every
    atomic; the gradient scatter needs none (the sums are only read after the kernel)."""
    for (case, kernel), r in reports.items():
        if kernel == "fs_bwd_kernel":
            assert r["atomics"] and set(r["atomics"]) == {"relaxed"}, (case, r["atomics"])


def test_no_register_spills(reports):
    for key, r in reports.items():
        assert r["spill_stores"] == 0 and r["spill_loads"] == 0, (key, r)
