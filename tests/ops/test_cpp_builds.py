"""The builds of the C++ kernels: baseline (``mononerd._C``) and AVX-512 (``_C_avx512``).

Both compile the same sources; the AVX-512 one only widens the simd vectors (16
float / 8 double lanes instead of 8 / 4) and lets the compiler use AVX-512 in the
auto-vectorised loops. The arithmetic of every lane is the same, so the two must
agree bit for bit. The module the ops use is picked at import (MONONERD_ISA).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mononerd.ops import _ext, frustum_to_voxel, volume_render

MODULES = _ext.cpp_modules()
TWO_BUILDS = len(MODULES) >= 2
needs_two = pytest.mark.skipif(not TWO_BUILDS, reason="one build of the kernels loads here")
ROOT = Path(__file__).resolve().parents[2]


def isa_of_subprocess(isa: str) -> subprocess.CompletedProcess:
    code = "from mononerd.ops import backends; print(backends()['cpp_isa'])"
    env = dict(os.environ, MONONERD_ISA=isa)
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)


@pytest.fixture
def with_module(monkeypatch):
    """Run the ops on a given build of the kernels."""

    def use(isa: str):
        monkeypatch.setattr(_ext, "_C", MODULES[isa])

    return use


def render_case(B, K, D, H, W, dtype, sdf_mode, seed):
    g = torch.Generator().manual_seed(seed)
    t = torch.sort(torch.rand(B, D + 1, generator=g, dtype=dtype) * 20 + 1, dim=1).values
    ray_norm = 1 + 0.2 * torch.rand(B, H, W, generator=g, dtype=dtype)
    field = torch.randn(B, D, H, W, generator=g, dtype=dtype) * (0.3 if sdf_mode else 2.0)
    if not sdf_mode:
        field = field.abs()
    values = torch.rand(B, K, D, H, W, generator=g, dtype=dtype) if K else None
    beta = torch.tensor(0.05, dtype=dtype)
    return values, t, ray_norm, field, beta


def render_all(case, sdf_mode):
    """Forward outputs (with weights) and the gradients of a mixed loss."""
    values, t, ray_norm, field, beta = (x.clone().requires_grad_(x.is_floating_point())
                                        if x is not None else None for x in case)
    t.requires_grad_(False)
    ray_norm.requires_grad_(False)
    kw = dict(sdf=field, beta=beta) if sdf_mode else dict(density=field)
    out = volume_render(values, t, ray_norm, return_weights=True, backend="cpp", **kw)
    loss = out.depth.sum() + 0.3 * out.opacity.sum() + 0.1 * (out.weights ** 2).sum()
    if values is not None:
        loss = loss + (out.values * torch.linspace(0.5, 1.5, out.values.shape[1])[:, None, None]
                       .to(out.values.dtype)).sum()
    wrt = [x for x in (values, field, beta if sdf_mode else None) if x is not None]
    return [x for x in out if x is not None] + list(torch.autograd.grad(loss, wrt))


def test_selection_follows_the_cpu_and_MONONERD_ISA():
    """auto picks AVX-512 exactly when it is built and the CPU supports it; avx2 forces
    the baseline; a bad value is a clear error."""
    base = _ext._C_BASE
    assert base is not None
    auto = isa_of_subprocess("auto")
    assert auto.returncode == 0, auto.stderr
    expected = "avx512" if "avx512" in MODULES and base.cpu_has_avx512() else base.isa
    assert auto.stdout.strip() == expected
    forced = isa_of_subprocess("avx2")
    assert forced.returncode == 0, forced.stderr
    assert forced.stdout.strip() == base.isa
    bad = isa_of_subprocess("sse9")
    assert bad.returncode != 0 and "MONONERD_ISA must be one of" in bad.stderr
    for isa, m in MODULES.items():
        assert m.isa == isa
        assert m.simd_bytes == (64 if isa == "avx512" else 32)


def test_every_built_module_imports_next_to_the_other():
    """Each kernel module the build left in the package imports after the baseline one
    (both bind the same C++ types: a type registered globally by the first made the
    second's import fail, and the AVX-512 build was silently never used). The AVX-512
    module is imported only where the CPU has AVX-512, as the loader does."""
    import importlib.machinery

    import mononerd

    pkg = Path(mononerd.__file__).parent
    built = sorted({p.name.split(".")[0] for p in pkg.iterdir()
                    if p.name.startswith("_C") and
                    p.name.endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES))})
    assert "_C" in built
    # without AVX-512 the AVX-512 module's code stops the process (SIGILL)
    built = [b for b in built if b != "_C_avx512" or _ext._C_BASE.cpu_has_avx512()]
    code = ("import importlib, sys\n"
            "import mononerd._C\n"
            "for name in sys.argv[1:]:\n"
            "    importlib.import_module('mononerd.' + name)\n")
    run = subprocess.run([sys.executable, "-c", code, *built], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    if "_C_avx512" in built:
        assert "avx512" in MODULES
        if os.environ.get("MONONERD_ISA", "auto").strip().lower() in ("auto", ""):
            assert _ext.backends()["cpp_isa"] == "avx512"


@needs_two
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("sdf_mode", [True, False], ids=["sdf", "density"])
@pytest.mark.parametrize("B, K, D, H, W", [(1, 3, 30, 3, 40), (2, 1, 9, 2, 17), (1, 0, 13, 1, 5),
                                           (1, 4, 1, 2, 33), (1, 3, 8, 1, 16)])
def test_volume_render_builds_agree_bitwise(with_module, dtype, sdf_mode, B, K, D, H, W):
    """W around the lane-group sizes of both builds (8/16 float, 4/8 double lanes), D
    around the forward's block of 8 planes, partial and full groups."""
    case = render_case(B, K, D, H, W, dtype, sdf_mode, seed=B * 100 + W)
    results = {}
    for isa in MODULES:
        with_module(isa)
        results[isa] = render_all(case, sdf_mode)
    ref = results.pop(_ext._C_BASE.isa)
    for isa, got in results.items():
        for a, b in zip(got, ref):
            assert torch.equal(a, b), isa


@needs_two
@pytest.mark.parametrize("cl", [False, True], ids=["ncdhw", "channels_last"])
@pytest.mark.parametrize("C", [3, 32])
def test_frustum_to_voxel_builds_agree(with_module, cl, C):
    """The frustum op has no explicit simd code, only loops the compiler vectorises
    (wider with AVX-512): the same results within float32 rounding of the sums."""
    from mononerd.ops import VoxelGrid

    g = torch.Generator().manual_seed(C)
    f = torch.randn(1, C, 10, 9, 23, generator=g)
    d = torch.randn(1, 1, 10, 9, 23, generator=g)
    if cl:
        f = f.to(memory_format=torch.channels_last_3d)
    proj = torch.tensor([[[50.0, 0, 11.0, 0.5], [0, 50.0, 4.5, 0.01], [0, 0, 1, 0.002]]])
    grid = VoxelGrid(x=(1.5, 9.5), y=(-4.0, 4.0), z=(-2.0, 1.5), voxel_size=(0.5, 0.4, 0.5))
    results = {}
    for isa in MODULES:
        with_module(isa)
        a, b = f.clone().requires_grad_(True), d.clone().requires_grad_(True)
        out = frustum_to_voxel(a, proj, (9.0, 23.0), (2.0, 8.0), grid, density=b, backend="cpp")
        gout = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
        results[isa] = [out] + list(torch.autograd.grad(out, [a, b], gout))
    ref = results.pop(_ext._C_BASE.isa)
    for got in results.values():
        for a, b in zip(got, ref):
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


@needs_two
@pytest.mark.slow
def test_baseline_build_passes_the_cpp_tests():
    """The whole cpp part of the op suite (edge cases, bad input, gradcheck) once more,
    in a subprocess that loads the baseline build."""
    if _ext.ext() is _ext._C_BASE:
        pytest.skip("the baseline build is already the one under test")
    env = dict(os.environ, MONONERD_ISA="avx2")
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k",
           "cpp and not triton and not builds", str(ROOT / "tests" / "ops")]
    run = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert " passed" in run.stdout
