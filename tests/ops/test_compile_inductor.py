"""The fused ops under ``torch.compile`` with the default (inductor) backend on the CPU:
one whole graph (``fullgraph=True``: no graph break, no host sync in the ops' Python
wrappers while tracing), the same values and gradients as eager. Small sizes; inductor's
C++ code generation dominates the time (a few seconds per graph)."""

from __future__ import annotations

import pytest
import torch

from mononerd.ops import VoxelGrid, backends, frustum_to_voxel, sample_frustum, volume_render

pytestmark = pytest.mark.skipif(not backends().get("cpp", False),
                                reason="C++ extension not built")


@pytest.fixture(autouse=True)
def _fresh_dynamo():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def _check(fn, inputs):
    compiled = torch.compile(fn, fullgraph=True)
    ref = fn(*inputs)
    got = compiled(*inputs)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
    for a, b in zip(torch.autograd.grad(got, inputs), torch.autograd.grad(ref, inputs)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("backend", ["cpp", "torch"])
def test_volume_render_inductor(backend):
    g = torch.Generator().manual_seed(0)
    B, K, D, H, W = 2, 3, 6, 3, 5
    t = torch.linspace(2.0, 8.0, D + 1).expand(B, D + 1).contiguous()
    ray_norm = 1.0 + 0.1 * torch.rand(B, H, W, generator=g)
    values = torch.rand(B, K, D, H, W, generator=g).requires_grad_()
    sdf = torch.randn(B, D, H, W, generator=g).requires_grad_()
    beta = torch.tensor(0.3).requires_grad_()

    def fn(values, sdf, beta):
        out = volume_render(torch.sigmoid(values), t, ray_norm, sdf=2.0 * sdf, beta=beta,
                            backend=backend)
        return (out.values ** 2).sum() + out.depth.sum() + out.opacity.mean()

    _check(fn, (values, sdf, beta))


@pytest.mark.parametrize("backend", ["cpp", "torch"])
def test_frustum_ops_inductor(backend):
    g = torch.Generator().manual_seed(1)
    B, C, D, H, W = 1, 4, 5, 6, 7
    grid = VoxelGrid(x=(2.0, 8.0), y=(-3.0, 3.0), z=(-2.0, 1.0), voxel_size=1.0)
    proj = torch.tensor([[[10.0, 0.0, 6.0, 0.0], [0.0, 10.0, 5.0, 0.0], [0.0, 0.0, 1.0, 0.0]]])
    features = torch.randn(B, C, D, H, W, generator=g).requires_grad_()
    density = torch.rand(B, 1, D, H, W, generator=g).requires_grad_()
    points = torch.rand(B, 20, 3, generator=g) * torch.tensor([4.0, 3.0, 5.0]) + torch.tensor(
        [-2.0, -1.5, 2.5])

    def fn(features, density):
        f = torch.relu(features) + 0.1
        v = frustum_to_voxel(f, proj, (20.0, 28.0), (2.0, 8.0), grid, density=density * 2.0,
                             backend=backend)
        s = sample_frustum(f, points, proj, (20.0, 28.0), (2.0, 8.0), backend=backend)
        return v.pow(2).sum() + s.sum()

    _check(fn, (features, density))
