"""pytest-benchmark cases of the detector (2 threads): the representation's forward +
backward and a whole training step at the synthetic and KITTI configs, ops_backend
auto vs torch.

    pytest bench/bench_model.py --benchmark-enable

Same cases as ``mononerd bench --only model`` (mononerd/benchmarks/model.py).
"""

import pytest

from mononerd.benchmarks.model import CONFIGS, representation_call, step_call


@pytest.mark.parametrize("backend", ["auto", "torch"])
@pytest.mark.parametrize("config", CONFIGS)
def test_representation_forward_backward(benchmark, config, backend):
    call = representation_call(config, backend, quick=False)
    benchmark.group = f"representation fwd+bwd, {config}"
    benchmark.pedantic(call, rounds=3 if config == "synthetic" else 1, warmup_rounds=1)


@pytest.mark.parametrize("backend", ["auto", "torch"])
@pytest.mark.parametrize("config", CONFIGS)
def test_training_step(benchmark, config, backend):
    call = step_call(config, backend, quick=False)
    benchmark.group = f"training step, {config}"
    benchmark.pedantic(call, rounds=3 if config == "synthetic" else 1, warmup_rounds=1)
