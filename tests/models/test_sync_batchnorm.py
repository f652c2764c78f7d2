"""SyncBatchNorm: exactly BatchNorm in one process; two gloo processes of one frame each
equal one process of both frames (outputs, loss, gradients, running statistics)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
from torch import nn

from mononerd.models.sync_batchnorm import SyncBatchNorm, _SyncBatchNormFn, convert_sync_batchnorm

HERE = Path(__file__).resolve().parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("kind,shape,momentum", [(nn.BatchNorm1d, (5, 3), 0.1),
                                                 (nn.BatchNorm2d, (2, 3, 4, 5), 0.3),
                                                 (nn.BatchNorm3d, (2, 3, 2, 4, 5), None)])
def test_one_process_is_exactly_batchnorm(kind, shape, momentum):
    torch.manual_seed(0)
    bn = kind(3, eps=1e-3, momentum=momentum)
    with torch.no_grad():
        bn.weight.uniform_(0.5, 1.5)
        bn.bias.uniform_(-1, 1)
    ref = kind(3, eps=1e-3, momentum=momentum)
    ref.load_state_dict(bn.state_dict())
    sync = convert_sync_batchnorm(bn)
    assert isinstance(sync, SyncBatchNorm) and sync.weight is bn.weight
    assert list(sync.state_dict()) == list(ref.state_dict())
    for _ in range(3):
        x = 2.0 * torch.randn(shape) + 1.0
        xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
        ya, yb = sync(xa), ref(xb)
        assert torch.equal(ya, yb)
        g = torch.randn(shape)
        ya.backward(g)
        yb.backward(g)
        assert torch.equal(xa.grad, xb.grad)
        assert torch.equal(sync.weight.grad, ref.weight.grad)
        assert torch.equal(sync.bias.grad, ref.bias.grad)
        for k, v in ref.state_dict().items():
            assert torch.equal(sync.state_dict()[k], v), k
    sync.eval(), ref.eval()
    x = torch.randn(shape)
    assert torch.equal(sync(x), ref(x))


def test_converter_keeps_parameters_buffers_and_keys():
    model = nn.Sequential(nn.Conv2d(3, 4, 1), nn.BatchNorm2d(4),
                          nn.Sequential(nn.Conv3d(4, 2, 1), nn.BatchNorm3d(2, eps=1e-3)))
    model[2][1].momentum = 0.01
    params = list(model.parameters())
    state = {k: v.clone() for k, v in model.state_dict().items()}
    model.eval()
    assert convert_sync_batchnorm(model) is model
    assert isinstance(model[1], SyncBatchNorm) and isinstance(model[2][1], SyncBatchNorm)
    assert (model[2][1].eps, model[2][1].momentum, model[2][1].training) == (1e-3, 0.01, False)
    assert all(a is b for a, b in zip(model.parameters(), params))
    assert list(model.state_dict()) == list(state)
    for k, v in model.state_dict().items():
        assert torch.equal(v, state[k])


def test_bad_input_dim():
    with pytest.raises(ValueError, match="2D to 5D"):
        SyncBatchNorm(3)(torch.randn(3))


def test_synchronised_path_in_a_one_rank_group(tmp_path):
    """The all-gather statistics and the hand-written backward (forced in a world of one
    rank) against BatchNorm's autograd, in float64."""
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0,
                            world_size=1)  # fmt: skip
    try:
        torch.manual_seed(1)
        x = (3.0 * torch.randn(2, 3, 4, 5, 6, dtype=torch.float64) + 2.0).requires_grad_()
        w = torch.rand(3, dtype=torch.float64, requires_grad=True)
        b = torch.randn(3, dtype=torch.float64, requires_grad=True)
        sync = SyncBatchNorm(3).double()
        mean, var, count = sync._global_stats(x, 1)
        assert count == 2 * 4 * 5 * 6
        torch.testing.assert_close(mean, x.mean((0, 2, 3, 4)))
        torch.testing.assert_close(var, x.var((0, 2, 3, 4), correction=0))
        y = _SyncBatchNormFn.apply(x, w, b, mean, torch.rsqrt(var + 1e-5), float(count), None)
        x2, w2, b2 = (t.detach().clone().requires_grad_() for t in (x, w, b))
        y2 = torch.nn.functional.batch_norm(x2, None, None, w2, b2, training=True, eps=1e-5)
        torch.testing.assert_close(y, y2)
        g = torch.randn_like(y)
        y.backward(g)
        y2.backward(g)
        for a, c in [(x.grad, x2.grad), (w.grad, w2.grad), (b.grad, b2.grad)]:
            torch.testing.assert_close(a, c)
    finally:
        dist.destroy_process_group()


def test_two_gloo_processes_equal_one_process(tmp_path):
    single, ddp = tmp_path / "single", tmp_path / "ddp"
    single.mkdir(), ddp.mkdir()
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(HERE.parents[1]), os.environ.get("PYTHONPATH", "")]))
    worker = str(HERE / "sync_bn_worker.py")
    one = subprocess.run([sys.executable, worker, str(single)], env=env, capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert one.returncode == 0, one.stderr[-3000:]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node",
           "2", "--master_addr", "127.0.0.1", "--master_port", str(_free_port()), worker,
           str(ddp)]  # fmt: skip
    two = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert two.returncode == 0, two.stderr[-3000:]
    ref = torch.load(single / "rank0.pt")
    ranks = [torch.load(ddp / f"rank{r}.pt") for r in range(2)]
    close = dict(rtol=1e-5, atol=1e-6)
    for step, want in enumerate(ref[:-1]):
        got = [r[step] for r in ranks]
        torch.testing.assert_close(torch.cat([got[0]["output"], got[1]["output"]])[[0, 1]],
                                   want["output"][[0, 1]], **close)  # rank r has frame r
        torch.testing.assert_close((got[0]["loss"] + got[1]["loss"]) / 2, want["loss"], **close)
        for g in got:
            assert set(g["grads"]) == set(want["grads"])
            for k, v in want["grads"].items():
                torch.testing.assert_close(g["grads"][k], v, **close, msg=f"step {step} {k}")
            for k, v in want["buffers"].items():
                torch.testing.assert_close(g["buffers"][k], v, **close, msg=f"step {step} {k}")
    for r in ranks:
        torch.testing.assert_close(r[-1]["eval_output"], ref[-1]["eval_output"], **close)
