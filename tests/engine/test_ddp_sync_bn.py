"""``mononerd train`` under torchrun with ``train.sync_bn``: two gloo processes of one
frame each equal one process of both frames for a model with batch norm (weights and
running statistics after two steps, logged loss and gradient norm)."""

from __future__ import annotations

import torch
from conftest import write_config
from test_ddp import _log, torchrun_train

from mononerd.config import load_config
from mononerd.engine.checkpoint import load_checkpoint
from mononerd.engine.trainer import train


def test_sync_bn_two_gloo_processes_equal_one_process(synth_root, tmp_path):
    from bn_stub_model import BNStubModel

    steps = 2
    one = write_config(tmp_path / "one.yaml", synth_root, batch_size=2, epochs=1)
    two = write_config(tmp_path / "two.yaml", synth_root, batch_size=1, epochs=1, sync_bn=True)
    torchrun_train(two, tmp_path / "ddp", steps, "bn_stub_model:BNStubModel")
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
