"""The Triton kernels compiled for an H100 (sm_90) without a GPU
(:mod:`mononerd.benchmarks.triton_compile`, run in a subprocess without
``TRITON_INTERPRET``): the properties issue 13 asks of the compiled code, checked on every
run of the suite. Compile-only; nothing runs on a GPU."""

from __future__ import annotations

import importlib.util
import inspect
import json
import os
import subprocess
import sys

import pytest
import torch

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


def test_volume_render_loops_have_no_barrier_and_prefetch(reports):
    """Each pixel's channels stay in its thread: no barrier (nor shared-memory round trip)
    inside the plane loops, only the per-program reductions after them. The loop body
    holds PF planes, each with its own loads (forward: field, t[d], t[d + 1] and K values;
    backward with a values gradient: the same): PF x (K + 3) loads in the loop. In float32
    (the training dtype) none of them is read in the iteration that issues it, so the
    warp never waits for a load it just issued (a register move at the loop's end, to
    rotate the ring, would wait: the refill comes after the slot's last use for that)."""
    from mononerd.ops.triton import volume_render as tv

    for (case, kernel), r in reports.items():
        if not kernel.startswith("vr_"):
            continue
        assert r["loop_barriers"] == 0 and r["shared"] <= 64, (case, kernel, r)
        dtype = torch.float64 if "f64" in case else torch.float32
        K = 3
        pf = tv._prefetch(K + 1, dtype)
        assert pf > 1 and r["loop_loads"] == pf * (K + 3), (case, kernel, r["loop_loads"], pf)
        if dtype == torch.float32:
            assert r["loop_loads_waited"] == 0, (case, kernel, r["loop_loads_waited"])


def test_frustum_gather_is_compiled_once_for_any_channel_count(reports):
    """The channel blocks are a loop, not copies of the 8-corner gather and scatter: with
    C = 64 (two blocks) the kernels hold no more loads than with C = 32 (one block);
    unrolled, they held 320 / 216 against 192 / 144."""
    for kernel in ("fs_fwd_kernel", "fs_bwd_kernel"):
        one = reports[("frustum_to_voxel f32 NCDHW", kernel)]
        two = reports[("frustum_to_voxel f32 NCDHW C=64", kernel)]
        assert two["loop_loads"] > 0 and two["global_loads"] <= one["global_loads"], (
            kernel, one, two)


def test_volume_render_compiles_once_for_every_plane_count():
    """D is a runtime argument of both kernels (one compiled kernel for any plane count);
    K, the channel count, stays a compile-time constant (the channels live in registers)."""
    from mononerd.ops.triton import volume_render as tv

    for kernel in (tv._vr_fwd_kernel, tv._vr_bwd_kernel):
        params = inspect.signature(kernel.fn).parameters.values()  # jit or interpreted
        constexprs = {p.name for p in params if "constexpr" in str(p.annotation)}
        assert "D" not in constexprs and "K" in constexprs, constexprs
