"""Training, evaluation and inference under faults, through the command line as a user
runs it: two jobs on one run folder, SIGTERM / SIGKILL / a second Ctrl-C, divergence,
full disks (RLIMIT_FSIZE), output paths that cannot be written, broken checkpoints."""

from __future__ import annotations

import contextlib
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mononerd.cli import main
from mononerd.engine.checkpoint import load_checkpoint, save_checkpoint
from mononerd.engine.trainer import train

MODEL = "stub_model:StubModel"
HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


def _train(cfg, out, *extra):
    return main(["train", cfg.source, "--model", MODEL, "--out", str(out), "--no-eval", "--quiet",
                 *extra])  # fmt: skip


def _steps(run):
    return [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()]


@contextlib.contextmanager
def file_size_limit(nbytes: int):
    """Files written in the block may not grow past ``nbytes`` (a full disk: the write
    fails with EFBIG; Python ignores SIGXFSZ)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))


def _start_job(cfg, out, *extra):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(HERE)]))
    cmd = [sys.executable, "-m", "mononerd", "train", cfg.source, "--model", MODEL, "--out",
           str(out), "--no-eval", "--quiet", *extra]  # fmt: skip
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip


def _wait_for_steps(proc, run, n, timeout=120.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if (run / "log.jsonl").is_file() and len(_steps(run)) >= n:
            return
        if proc.poll() is not None:
            raise AssertionError(f"the job ended early: {proc.communicate()}")
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("the job logged no steps in time")


def test_one_job_per_run_folder_sigterm_saves_and_sigkill_leaves_no_stuck_lock(
        tiny_cfg, tmp_path, capsys):  # fmt: skip
    cfg = tiny_cfg(epochs=100000, checkpoint_every=0)
    run = tmp_path / "run"
    job = _start_job(cfg, run)
    try:
        _wait_for_steps(job, run, 3)
        # a second job on the folder: an error, and the folder is left as it is
        for extra in ([], ["--resume"], ["--overwrite"]):
            assert _train(cfg, run, *extra) == 1
            assert "in use by another job" in capsys.readouterr().err
        # SIGTERM: last.pt at the current step, a message, a non-zero exit
        job.send_signal(signal.SIGTERM)
        _, err = job.communicate(timeout=60)
    finally:
        job.kill()
    assert job.returncode == 128 + signal.SIGTERM, err
    assert "terminated (SIGTERM) at step" in err and "saved" in err and "Traceback" not in err
    steps = _steps(run)
    assert steps == list(range(1, len(steps) + 1))  # one job's steps, in order
    assert load_checkpoint(run / "last.pt")["step"] == steps[-1]
    # SIGKILL during a resumed run: its lock goes with it, the next start cleans up
    job = _start_job(cfg, run, "--resume")
    try:
        _wait_for_steps(job, run, len(steps) + 2)
    finally:
        job.kill()
        job.wait()
    (run / ".last.pt.tmp4242").write_bytes(b"PK half a checkpoint")
    done = load_checkpoint(run / "last.pt")["step"]
    assert _train(cfg, run, "--resume", "--max-steps", str(done + 1)) == 0, capsys.readouterr()
    assert load_checkpoint(run / "last.pt")["step"] == done + 1
    assert not list(run.glob(".*.tmp*"))


def test_divergence_stops_before_writing_non_finite_weights(tiny_cfg, tmp_path, capsys,
                                                            monkeypatch):  # fmt: skip
    import stub_model

    class Diverging(stub_model.StubModel):
        """From the 4th training step on, a finite loss with NaN gradients."""

        calls = 0

        def forward(self, batch):
            out = super().forward(batch)
            if self.training:
                Diverging.calls += 1
                if Diverging.calls >= 4:  # d sqrt(|x|)/dx at 0: inf * 0 = NaN
                    out["loss"] = out["loss"] + 0.0 * torch.sqrt(
                        (self.offset - self.offset.detach()).abs()).sum()
            return out

    monkeypatch.setattr(stub_model, "Diverging", Diverging, raising=False)
    cfg = tiny_cfg(epochs=2)
    run = tmp_path / "run"
    rc = main(["train", cfg.source, "--model", "stub_model:Diverging", "--out", str(run),
               "--no-eval", "--quiet", "--max-steps", "4"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 1
    assert "training diverged at step 4" in err and "train.lr" in err and "grad_clip" in err
    assert "(step 2) is the last good checkpoint" in err
    state = load_checkpoint(run / "last.pt")
    assert state["step"] == 2 and all(torch.isfinite(v).all() for v in state["model"].values())
    assert sorted(p.name for p in run.glob("epoch_*.pt")) == ["epoch_1.pt"]
    # a checkpoint with non-finite weights: eval refuses it
    state["model"]["offset"] = torch.full_like(state["model"]["offset"], float("nan"))
    save_checkpoint(state, tmp_path / "nan.pt")
    rc = main(["eval", cfg.source, "--ckpt", str(tmp_path / "nan.pt"), "--model", MODEL,
               "--out", str(tmp_path / "ev")])  # fmt: skip
    assert rc == 1 and "inf/NaN" in capsys.readouterr().err


def test_a_second_interrupt_during_the_save_keeps_the_old_checkpoint(tiny_cfg, tmp_path,
                                                                     capsys, monkeypatch):
    import stub_model

    from mononerd.engine import trainer as ck  # the trainer's save_checkpoint

    monkeypatch.setattr(stub_model, "Interrupted", stub_model.interrupting(4), raising=False)
    real_save, saves = ck.save_checkpoint, []

    def save(state, path):
        saves.append(state["step"])
        if len(saves) == 2:  # the save of the interrupt: Ctrl-C again, in torch.save
            raise KeyboardInterrupt
        return real_save(state, path)

    monkeypatch.setattr(ck, "save_checkpoint", save)
    cfg = tiny_cfg(epochs=2)
    run = tmp_path / "run"
    rc = main(["train", cfg.source, "--model", "stub_model:Interrupted", "--out", str(run),
               "--no-eval", "--quiet"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 130 and saves == [2, 3]
    assert "interrupted at step 3" in err and "still holds step 2" in err
    assert "saved" not in err
    assert load_checkpoint(run / "last.pt")["step"] == 2
    # one Ctrl-C: saved at the current step
    stub_model.Interrupted.calls = 0
    monkeypatch.setattr(ck, "save_checkpoint", real_save)
    rc = main(["train", cfg.source, "--model", "stub_model:Interrupted", "--out",
               str(tmp_path / "r2"), "--no-eval", "--quiet"])  # fmt: skip
    assert rc == 130 and "saved" in capsys.readouterr().err
    assert load_checkpoint(tmp_path / "r2" / "last.pt")["step"] == 3


def test_resume_restores_a_lost_epoch_checkpoint_and_removes_temporary_files(tiny_cfg, tmp_path,
                                                                             stub):
    cfg = tiny_cfg(epochs=2)
    run = tmp_path / "run"
    train(cfg, run, model_factory=stub, progress=False, evaluate=False)
    (run / "epoch_2.pt").unlink()  # killed between last.pt and epoch_2.pt
    for name in (".last.pt.tmp123", ".epoch_2.pt.tmp77", ".log.jsonl.tmp9"):
        (run / name).write_bytes(b"partial")
    train(cfg, run, resume=True, model_factory=stub, progress=False, evaluate=False)
    a, b = load_checkpoint(run / "epoch_2.pt")["model"], load_checkpoint(run / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not list(run.glob(".*.tmp*"))


def test_a_failed_log_rewrite_keeps_the_log(tiny_cfg, tmp_path, capsys):
    cfg = tiny_cfg(epochs=2)
    run = tmp_path / "run"
    assert _train(cfg, run) == 0
    before = (run / "log.jsonl").read_text()
    assert len(before) > 400
    capsys.readouterr()
    with file_size_limit(300):
        rc = _train(cfg, run, "--resume")
    err = capsys.readouterr().err
    assert rc == 1 and "log.jsonl failed: the disk is full" in err
    assert (run / "log.jsonl").read_text() == before


def test_full_disk_during_a_checkpoint_and_an_eval_is_a_clear_error(tiny_cfg, tmp_path, capsys):
    cfg = tiny_cfg(epochs=1)
    run = tmp_path / "run"
    with file_size_limit(16_000):  # the log fits, a checkpoint (33 kB) does not
        rc = _train(cfg, run)
    err = capsys.readouterr().err
    assert rc == 1 and "last.pt failed: the write stopped short: the disk is full" in err
    assert "last.pt is not written" in err and "Traceback" not in err
    assert sorted(p.name for p in run.iterdir()) == [".lock", "log.jsonl"]  # no partial file
    assert _train(cfg, run, "--overwrite") == 0
    capsys.readouterr()
    ev = tmp_path / "ev"
    with file_size_limit(100):  # a detection file is longer
        rc = main(["eval", cfg.source, "--ckpt", str(run / "last.pt"), "--model", MODEL,
                   "--out", str(ev)])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 1 and "the disk is full" in err and "Traceback" not in err
    assert list((ev / "data").iterdir()) == []  # no detection file that looks complete


def test_outputs_that_cannot_be_written(tiny_cfg, tmp_path, capsys, synth_root):
    cfg = tiny_cfg(epochs=1)
    run = tmp_path / "run"
    assert _train(cfg, run) == 0
    ckpt = str(run / "last.pt")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    capsys.readouterr()
    for out in (a_file, a_file / "sub"):
        cmds = [
            ["train", cfg.source, "--model", MODEL, "--out", str(out), "--no-eval"],
            ["eval", cfg.source, "--ckpt", ckpt, "--model", MODEL, "--out", str(out)],
            ["infer", "--ckpt", ckpt, "--model", MODEL, "--data", str(synth_root), "--out",
             str(out), "--no-pictures"],
            ["make-synthetic", "--out", str(out), "--frames", "1", "--size", "32x32", "--quiet"],
            ["demo", "--out", str(out), "--quick", "--model", MODEL, "--quiet"],
            ["eval-kitti", "--label-dir", str(synth_root / "training" / "label_2"),
             "--det-dir", str(synth_root / "training" / "label_2"), "--json",
             str(out / "res.json")],
        ]  # fmt: skip
        for cmd in cmds:
            assert main(cmd) == 1, cmd
            err = capsys.readouterr().err
            assert "is a file, not a folder" in err and "Traceback" not in err, (cmd, err)
    assert a_file.read_text() == "x"


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_device_cuda_without_cuda(tiny_cfg, tmp_path, capsys, synth_root):
    cfg = tiny_cfg(epochs=1)
    run = tmp_path / "run"
    assert _train(cfg, run) == 0
    ckpt = str(run / "last.pt")
    capsys.readouterr()
    for cmd in (["eval", cfg.source, "--ckpt", ckpt, "--model", MODEL, "--device", "cuda"],
                ["infer", "--ckpt", ckpt, "--model", MODEL, "--data", str(synth_root),
                 "--device", "cuda", "--out", str(tmp_path / "inf")]):  # fmt: skip
        assert main(cmd) == 1
        assert "CUDA is not available" in capsys.readouterr().err


def test_broken_checkpoints_are_clear_errors(tiny_cfg, tmp_path, capsys, synth_root):
    cfg = tiny_cfg(epochs=1)
    good = tmp_path / "good"
    assert _train(cfg, good) == 0
    state = load_checkpoint(good / "last.pt")
    capsys.readouterr()

    def variant(name, **change):
        run = tmp_path / name
        run.mkdir()
        st = {k: v for k, v in state.items() if k not in change}
        st.update({k: v for k, v in change.items() if v is not None})
        torch.save(st, run / "last.pt")
        return run

    cases = {
        "keys": (variant("keys", model={"conv.weight": state["model"]["conv.weight"]}),
                 "do not fit the model StubModel of the config: missing"),
        "optimizer": (variant("optimizer", optimizer=None), "no 'optimizer' entry"),
        "config": (variant("config", config=None), "no 'config' entry"),
    }
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "last.pt").write_bytes(b"")
    for name, (run, msg) in cases.items():
        ck = str(run / "last.pt")
        cmds = [["train", cfg.source, "--model", MODEL, "--out", str(run), "--resume",
                 "--no-eval"]]  # fmt: skip
        if name != "optimizer":
            cmds.append(["infer", "--ckpt", ck, "--model", MODEL, "--data", str(synth_root),
                         "--out", str(tmp_path / "inf"), "--no-pictures"])  # fmt: skip
        if name == "keys":
            cmds.append(["eval", cfg.source, "--ckpt", ck, "--model", MODEL])
        for cmd in cmds:
            assert main(cmd) == 1, cmd
            err = capsys.readouterr().err
            assert msg in err and "Traceback" not in err, (cmd, err)
    assert main(["eval", cfg.source, "--ckpt", str(empty / "last.pt"), "--model", MODEL]) == 1
    assert "empty file (0 bytes)" in capsys.readouterr().err


def test_argument_checks_of_train(tiny_cfg, tmp_path, capsys):
    cfg = tiny_cfg(epochs=1)
    for epochs in ("0", "-2"):
        assert _train(cfg, tmp_path / "r", "--epochs", epochs) == 1
        assert "train.epochs must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "r" / "last.pt").exists()
    cached = tiny_cfg(epochs=1)
    cached.data.cache = True
    res = train(cached, tmp_path / "c", workers=2, model_factory="stub_model:StubModel",
                progress=False, evaluate=False)  # fmt: skip
    assert res["step"] == 2
    assert "--workers 2 ignored" in capsys.readouterr().err


def test_an_image_smaller_than_the_network_allows(tmp_path, capsys, synth_root):
    """The real detector (shipped synthetic config: SPP pools up to 16 x 16 at stride 4)
    on a 40 x 120 image read at scale 0.25: the minimum size, not an avg_pool2d traceback."""
    import numpy as np
    from PIL import Image

    from mononerd.config import config_to_dict, load_config
    from mononerd.engine.model import build_model

    cfg = load_config("synthetic")
    save_checkpoint({"model": build_model(cfg).state_dict(), "config": config_to_dict(cfg)},
                    tmp_path / "real.pt")  # fmt: skip
    Image.fromarray(np.full((40, 120, 3), 128, np.uint8)).save(tmp_path / "small.png")
    rc = main(["infer", "--ckpt", str(tmp_path / "real.pt"), "--image", str(tmp_path / "small.png"),
               "--calib", str(synth_root / "training" / "calib" / "000000.txt"), "--out",
               str(tmp_path / "inf"), "--no-pictures"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 1 and "frame small: the network input is 32 x 32 pixels" in err
    assert "needs at least 61 x 61" in err and "Traceback" not in err


def test_a_huge_lr_stops_as_diverged_and_keeps_finite_checkpoints(tiny_cfg, tmp_path, capsys,
                                                                  monkeypatch):  # fmt: skip
    """lr 1e37: the weights overflow within a few steps (whichever check sees it first);
    an op refusing non-finite inputs in the forward is reported the same way."""
    cfg = tiny_cfg(epochs=6, lr=1e37, warmup_epochs=0.0)
    run = tmp_path / "run"
    assert _train(cfg, run) == 1
    err = capsys.readouterr().err
    assert "training diverged at step" in err and "Traceback" not in err
    for p in run.glob("*.pt"):
        assert all(torch.isfinite(v).all() for v in load_checkpoint(p)["model"].values()), p
    import stub_model

    class OpRefuses(stub_model.StubModel):
        def forward(self, batch):
            raise ValueError("iou_3d: a must be finite (no NaN or inf), got non-finite values")

    monkeypatch.setattr(stub_model, "OpRefuses", OpRefuses, raising=False)
    rc = main(["train", cfg.source, "--model", "stub_model:OpRefuses", "--out",
               str(tmp_path / "r2"), "--no-eval", "--quiet"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 1 and "training diverged at step 1: the forward pass met non-finite" in err
    assert "no checkpoint was written" in err
