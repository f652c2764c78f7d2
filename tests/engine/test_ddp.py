"""Two gloo processes (torchrun) equal one process with the same global batch.

This holds because every loss of the stand-in model is a mean over the samples of
the batch (DDP averages the ranks' gradients) and it has no batch norm.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import torch
from conftest import write_config

from mononerd.engine.checkpoint import load_checkpoint
from mononerd.engine.trainer import train

HERE = Path(__file__).resolve().parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _log(run):
    return [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]


def torchrun_train(config: Path, out: Path, steps: int, model: str) -> None:
    """``mononerd train CONFIG`` in two gloo processes (torchrun, CPU) for ``steps`` steps
    with the model factory ``model`` (a module of this folder)."""
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(HERE), str(HERE.parents[1]),
                                           os.environ.get("PYTHONPATH", "")]))  # fmt: skip
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1",
           "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "mononerd", "train", str(config),
           "--out", str(out), "--max-steps", str(steps), "--device", "cpu",
           "--workers", "0", "--no-eval", "--quiet", "--model", model]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_two_gloo_processes_equal_one_process(synth_root, tmp_path, stub):
    steps = 2
    one = write_config(tmp_path / "one.yaml", synth_root, batch_size=2, epochs=1)
    two = write_config(tmp_path / "two.yaml", synth_root, batch_size=1, epochs=1)
    torchrun_train(two, tmp_path / "ddp", steps, "stub_model:StubModel")
    from mononerd.config import load_config

    train(load_config(one), tmp_path / "single", max_steps=steps, model_factory=stub,
          progress=False, evaluate=False)  # fmt: skip
    a = load_checkpoint(tmp_path / "ddp" / "last.pt")
    b = load_checkpoint(tmp_path / "single" / "last.pt")
    assert a["step"] == b["step"] == steps and a["world_size"] == 2
    assert len(a["rng"]["ranks"]) == 2
    for k in b["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-5, atol=1e-6)
    la, lb = _log(tmp_path / "ddp"), _log(tmp_path / "single")
    assert [r["step"] for r in la] == [r["step"] for r in lb] == [1, 2]  # only rank 0 logs
    for ra, rb in zip(la, lb):
        assert abs(ra["loss"] - rb["loss"]) <= 1e-5 * abs(rb["loss"])
        assert abs(ra["grad_norm"] - rb["grad_norm"]) <= 1e-5 * rb["grad_norm"]
        assert ra["lr"] == rb["lr"]
