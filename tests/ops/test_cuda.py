"""The Triton kernels on a real CUDA device: tensors on a non-default device, a training
step's ops captured in a CUDA graph (no host sync, no host-to-device upload), and the
GPU benchmark's byte counts. The CUDA tests skip without a GPU (the interpreter runs
the parity tests of the other files there); ``python -m mononerd.benchmarks.gpu`` holds
the timed targets."""

from __future__ import annotations

import importlib.util

import pytest
import torch
from op_testing import rel_err

from mononerd.ops import VoxelGrid, frustum_to_voxel, volume_render

HAS_TRITON = importlib.util.find_spec("triton") is not None
needs_cuda = pytest.mark.skipif(not (torch.cuda.is_available() and HAS_TRITON),
                                reason="needs a CUDA device and triton")
needs_two = pytest.mark.skipif(not (torch.cuda.is_available() and HAS_TRITON
                                    and torch.cuda.device_count() >= 2),
                               reason="needs two CUDA devices")

GRID = VoxelGrid(x=(1.5, 9.5), y=(-4.0, 4.0), z=(-2.0, 1.5), voxel_size=(0.5, 0.4, 0.5))
PROJ = [[[50.0, 0.0, 20.0, 0.6], [0.0, 50.0, 10.0, 0.01], [0.0, 0.0, 1.0, 0.002]]]


def _inputs(device, seed=0):
    g = torch.Generator().manual_seed(seed)
    B, C, D, H, W, K = 1, 6, 9, 10, 21, 3
    cpu = dict(features=torch.randn(B, C, D, H, W, generator=g),
               density=torch.randn(B, 1, D, H, W, generator=g),
               values=torch.rand(B, K, D, H, W, generator=g),
               sdf=torch.randn(B, D, H, W, generator=g),
               t=torch.linspace(2.0, 8.0, D + 1).expand(B, D + 1).contiguous(),
               ray_norm=1.0 + 0.1 * torch.rand(B, H, W, generator=g),
               beta=torch.tensor(0.3), proj=torch.tensor(PROJ))
    return {k: v.to(device) for k, v in cpu.items()}


def _step(x, backend):
    """The two fused ops as a training step uses them, forward and backward: the input
    gradients (features, density, values, sdf, beta)."""
    leaves = [x[k].detach().requires_grad_() for k in ("features", "density", "values",
                                                       "sdf", "beta")]
    f, d, v, s, b = leaves
    vox = frustum_to_voxel(f, x["proj"], (21.0, 41.0), (2.0, 8.0), GRID, density=d,
                           backend=backend)
    out = volume_render(v, x["t"], x["ray_norm"], sdf=s, beta=b, backend=backend)
    loss = (vox * vox).mean() + out.values.square().mean() + out.depth.mean()
    return torch.autograd.grad(loss, leaves)


@needs_two
def test_triton_runs_on_the_tensors_device_not_the_current_one():
    """Tensors on cuda:1 while cuda:0 is current: the launches must go to cuda:1
    (Triton launches on the current device unless the wrapper guards them)."""
    torch.cuda.set_device(0)
    x = _inputs(torch.device("cuda", 1))
    got = _step(x, "triton")
    want = _step(x, "torch")
    assert torch.cuda.current_device() == 0
    for a, b in zip(got, want):
        assert a.device == torch.device("cuda", 1)
        assert rel_err(a, b) < 1e-4


@needs_cuda
def test_a_training_step_of_the_fused_ops_is_captured_in_a_cuda_graph():
    """Capture fails on a host sync or an upload from host memory: the fused ops'
    forward and backward make neither (value checks are off on CUDA by default, small
    parameters are uploaded once). Replays match an eager step on new inputs."""
    dev = torch.device("cuda")
    static = _inputs(dev)
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):  # warm-up: compiles the kernels, uploads the constants
        for _ in range(2):
            _step(static, "triton")
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = _step(static, "triton")
    fresh = _inputs(dev, seed=1)
    for k in static:  # every input (the seed changes ray_norm too)
        static[k].copy_(fresh[k])
    graph.replay()
    torch.cuda.synchronize()
    for a, b in zip(captured, _step(fresh, "triton")):
        assert rel_err(a, b) < 1e-5


def test_gpu_benchmark_counts_the_minimum_bytes():
    """volume_render at the KITTI size (B = 1, K = 3, D = 72, 80 x 312, float32): the
    forward reads values and sdf (21.6 + 7.2 MB) and writes 4 outputs per pixel; the
    backward reads values, sdf and the upstream gradients and writes both input
    gradients (28.8 MB more)."""
    from mononerd.benchmarks.gpu import render_bytes

    pix = 80 * 312
    vol = pix * 72 * 4
    fwd = render_bytes(1, 3, 72, 80, 312)
    bwd = render_bytes(1, 3, 72, 80, 312, backward=True)
    assert fwd == 4 * vol + pix * (4 + 3 * 4 + 2 * 4 + 12) + 73 * 4
    assert bwd == fwd + 4 * vol
    assert round(fwd / 1e6, 1) == 29.7 and round(bwd / 1e6, 1) == 58.4


def test_gpu_benchmark_needs_cuda(capsys):
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is here")
    from mononerd.benchmarks.gpu import main

    assert main([]) == 2
    assert "needs a CUDA device" in capsys.readouterr().err


@pytest.mark.skipif(not HAS_TRITON, reason="needs triton")
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the interpreter's numpy meets inf/NaN
def test_gpu_benchmark_runs_here_at_a_small_size(monkeypatch):
    """The benchmark's own code, on CPU tensors in the interpreter at the quick sizes with
    a stand-in timer, so that a GPU session spends its minutes on timing, not on a typo;
    and the helper step of the CUDA tests above against the reference."""
    if torch.cuda.is_available():
        pytest.skip("the real benchmark runs on the GPU")
    from mononerd.benchmarks import frustum_sampling as bf
    from mononerd.benchmarks import gpu
    from mononerd.benchmarks import volume_render as bv

    calls = []

    def fake_bench(fn):
        fn()
        calls.append(fn)
        return 1.0

    monkeypatch.setattr(gpu, "_bench", fake_bench)
    monkeypatch.setattr(gpu, "copy_bandwidth_gpu", lambda: 1e11)
    monkeypatch.setattr(torch.cuda, "empty_cache", lambda: None)
    monkeypatch.setattr(bv, "KITTI", bv.QUICK)
    monkeypatch.setattr(bf, "KITTI", bf.QUICK)
    copy_bps, result = gpu.rows(batch_sizes=(2,), device="cpu")
    assert copy_bps == 1e11 and len(result) == 4 and len(calls) == 6
    assert [r.op for r in result] == [
        "volume_render fwd kernel", "volume_render bwd kernel", "frustum_to_voxel forward",
        "frustum_to_voxel forward+backward"]
    assert result[0].min_bytes == gpu.render_bytes(**dict(bv.QUICK, B=2))
    assert all(r.line() for r in result)
    monkeypatch.undo()
    x = _inputs(torch.device("cpu"))
    for a, b in zip(_step(x, "triton"), _step(x, "torch")):
        assert rel_err(a, b) < 1e-4
