"""``mononerd train`` under torchrun with ``train.sync_bn``: two gloo processes of one
frame each equal one process of both frames for a model with batch norm (weights and
running statistics after two steps, logged loss and gradient norm)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch
from conftest import write_config
from test_ddp import _free_port, _log

from mononerd.config import load_config
from mononerd.engine.checkpoint import load_checkpoint
from mononerd.engine.trainer import train

HERE = Path(__file__).resolve().parent


def test_sync_bn_two_gloo_processes_equal_one_process(synth_root, tmp_path):
    from bn_stub_model import BNStubModel

    steps = 2
    one = write_config(tmp_path / "one.yaml", synth_root, batch_size=2, epochs=1)
    two = write_config(tmp_path / "two.yaml", synth_root, batch_size=1, epochs=1, sync_bn=True)
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(HERE), str(HERE.parents[1]),
                                           os.environ.get("PYTHONPATH", "")]))  # fmt: skip
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1",
           "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "mononerd", "train", str(two),
           "--out", str(tmp_path / "ddp"), "--max-steps", str(steps), "--device", "cpu",
           "--workers", "0", "--no-eval", "--quiet",
           "--model", "bn_stub_model:BNStubModel"]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    train(load_config(one), tmp_path / "single", max_steps=steps, model_factory=BNStubModel,
          progress=False, evaluate=False)  # fmt: skip
    a = load_checkpoint(tmp_path / "ddp" / "last.pt")
    b = load_checkpoint(tmp_path / "single" / "last.pt")
    assert a["world_size"] == 2 and list(a["model"]) == list(b["model"])
    assert "norm.running_var" in b["model"]
    for k in b["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-5, atol=1e-6, msg=k)
    for ra, rb in zip(_log(tmp_path / "ddp"), _log(tmp_path / "single")):
        assert abs(ra["loss"] - rb["loss"]) <= 1e-5 * abs(rb["loss"])
        assert abs(ra["grad_norm"] - rb["grad_norm"]) <= 1e-5 * rb["grad_norm"]
