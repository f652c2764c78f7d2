"""pytest-benchmark cases of frustum_to_voxel / sample_frustum at the KITTI size (2 threads).

    pytest bench/bench_frustum_sampling.py --benchmark-enable

Same inputs as ``mononerd bench --only frustum`` (mononerd/benchmarks/frustum_sampling.py).
"""

import pytest
import torch

from mononerd.benchmarks.frustum_sampling import (
    KITTI,
    VOXEL_COLUMNS,
    make_inputs,
    run_sdf,
    run_voxel,
    upstream_grad,
)


@pytest.mark.parametrize("column", list(VOXEL_COLUMNS))
def test_frustum_to_voxel_forward(benchmark, column):
    backend, layout = VOXEL_COLUMNS[column]
    inp = make_inputs(**KITTI, layout=layout)
    benchmark.group = "frustum_to_voxel forward"
    with torch.no_grad():
        benchmark(run_voxel, inp, backend, None)


@pytest.mark.parametrize("column", list(VOXEL_COLUMNS))
def test_frustum_to_voxel_forward_backward(benchmark, column):
    backend, layout = VOXEL_COLUMNS[column]
    inp = make_inputs(**KITTI, layout=layout, requires_grad=True)
    g = upstream_grad(inp, backend)
    benchmark.group = "frustum_to_voxel forward+backward"
    benchmark(run_voxel, inp, backend, g)


@pytest.mark.parametrize("column", list(VOXEL_COLUMNS))
def test_frustum_to_voxel_forward_backward_sum(benchmark, column):
    """The loss out.sum(): a broadcast (stride-0) upstream gradient."""
    backend, layout = VOXEL_COLUMNS[column]
    inp = make_inputs(**KITTI, layout=layout, requires_grad=True)
    benchmark.group = "frustum_to_voxel forward+backward, out.sum()"
    benchmark(run_voxel, inp, backend, "sum")


@pytest.mark.parametrize("backend", ["cpp", "torch"])
@pytest.mark.parametrize("backward", [False, True], ids=["forward", "forward+backward"])
def test_sample_frustum_sdf(benchmark, backend, backward):
    inp = make_inputs(**KITTI, requires_grad=backward)
    benchmark.group = f"sample_frustum sdf 20k points {'fwd+bwd' if backward else 'fwd'}"
    with torch.enable_grad() if backward else torch.no_grad():
        benchmark(run_sdf, inp, backend, backward)
