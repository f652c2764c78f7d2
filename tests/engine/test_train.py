"""Training loop: schedule, determinism, exact resume (also mid-epoch), Ctrl-C,
atomic checkpoints, data checks before training (stand-in model, CPU)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time

import pytest
import torch

from mononerd.cli import main
from mononerd.config import TrainConfig
from mononerd.data.kitti_format import KittiFormatError
from mononerd.engine.checkpoint import load_checkpoint, save_checkpoint
from mononerd.engine.datasets import DataError, epoch_batches, order_generator
from mononerd.engine.schedule import lr_at
from mononerd.engine.trainer import train

MODEL = "stub_model:StubModel"


def _weights(path):
    return load_checkpoint(path)["model"]


def _same(a, b):
    return set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)


def _log(run):
    return [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]


def test_schedule_warmup_decay_clip():
    tc = TrainConfig(lr=1e-3, warmup_epochs=1.0, warmup_div=10.0, decay_epochs=(3, 5),
                     lr_decay=0.1, lr_clip=2e-5)  # fmt: skip
    spe = 10
    assert lr_at(0, spe, tc) == pytest.approx(1e-4)
    assert lr_at(5, spe, tc) == pytest.approx(1e-4 + 0.9e-3 * 0.5)  # cosine half-way
    assert lr_at(9, spe, tc) < 1e-3 and lr_at(10, spe, tc) == pytest.approx(1e-3)
    assert lr_at(29, spe, tc) == pytest.approx(1e-3)
    assert lr_at(30, spe, tc) == pytest.approx(1e-4)
    assert lr_at(50, spe, tc) == pytest.approx(2e-5)  # 1e-5 clipped from below
    lrs = [lr_at(s, spe, tc) for s in range(10)]
    assert lrs == sorted(lrs)


def test_data_order_is_seeded_and_splits_like_distributed_sampler():
    one = epoch_batches(7, 4, order_generator(5, 2))
    assert one == epoch_batches(7, 4, order_generator(5, 2))
    assert one != epoch_batches(7, 4, order_generator(5, 3))
    assert sorted(i for b in one for i in b) == list(range(7))
    ranks = [epoch_batches(7, 2, order_generator(5, 2), r, 2) for r in range(2)]
    single = epoch_batches(7, 4, order_generator(5, 2))
    for k in range(len(single)):  # rank batches together = the one-process batch
        together = sorted(ranks[0][k] + ranks[1][k])
        assert set(together) >= set(single[k]) and len(ranks[0][k]) == len(ranks[1][k])


def test_identical_runs_and_mid_epoch_resume_are_bitwise_equal(tiny_cfg, tmp_path, stub):
    cfg = tiny_cfg(epochs=2)
    a = train(cfg, tmp_path / "a", model_factory=stub, progress=False, evaluate=False)
    assert a["steps_per_epoch"] == 2 and a["step"] == 4
    # two identical runs: the same weights after 2 steps (a's epoch_1.pt)
    train(cfg, tmp_path / "b", max_steps=2, model_factory=stub, progress=False, evaluate=False)
    assert _same(_weights(tmp_path / "a" / "epoch_1.pt"), _weights(tmp_path / "b" / "last.pt"))
    # 3 steps (stops mid-epoch 1), then resumed to the end
    c = train(cfg, tmp_path / "c", max_steps=3, model_factory=stub, progress=False,
              evaluate=False)  # fmt: skip
    state = load_checkpoint(tmp_path / "c" / "last.pt")
    assert c["step"] == 3 and state["step"] == 3 and state["epoch"] == 1
    assert {"model", "optimizer", "scheduler", "rng", "config"} <= set(state)
    assert {"torch", "numpy", "python"} <= set(state["rng"]["ranks"][0])
    assert state["rng"]["data_order"]["epoch"] == 1
    assert not _same(state["model"], _weights(tmp_path / "a" / "last.pt"))
    # the same --max-steps again: nothing left to do
    again = train(cfg, tmp_path / "c", resume=True, max_steps=3, model_factory=stub,
                  progress=False, evaluate=False)  # fmt: skip
    assert again["step"] == 3
    d = train(cfg, tmp_path / "c", resume=True, model_factory=stub, progress=False,
              evaluate=False)  # fmt: skip
    assert d["step"] == 4
    assert _same(_weights(tmp_path / "a" / "last.pt"), _weights(tmp_path / "c" / "last.pt"))
    la, lc = _log(tmp_path / "a"), _log(tmp_path / "c")
    assert [r["step"] for r in lc] == [1, 2, 3, 4]
    assert [r["lr"] for r in la] == [r["lr"] for r in lc]
    assert [r["loss"] for r in la] == [r["loss"] for r in lc]
    assert {"step", "epoch", "lr", "loss", "rgb", "depth", "loc", "seconds"} <= set(la[0])
    assert la[0]["lr"] == pytest.approx(cfg.train.lr / cfg.train.warmup_div)
    # epoch checkpoints: every epoch (checkpoint_every 1)
    assert sorted(p.name for p in (tmp_path / "a").glob("epoch_*.pt")) == [
        "epoch_1.pt", "epoch_2.pt"]  # fmt: skip
    assert _same(_weights(tmp_path / "a" / "epoch_2.pt"), _weights(tmp_path / "a" / "last.pt"))
    # a run folder is not overwritten by mistake
    with pytest.raises(ValueError, match="--resume"):
        train(cfg, tmp_path / "a", model_factory=stub, progress=False, evaluate=False)


def test_resume_of_a_checkpoint_older_than_an_option(tiny_cfg, tmp_path, stub, capsys):
    """A checkpoint written before an option existed resumes (the option takes the
    config's value, and resume says so); a changed model option still refuses."""
    cfg = tiny_cfg(epochs=2)
    run = tmp_path / "r"
    train(cfg, run, max_steps=3, model_factory=stub, progress=False, evaluate=False)
    state = load_checkpoint(run / "last.pt")
    del state["config"]["model"]["render"]["background_depth"]  # an option added later
    save_checkpoint(state, run / "last.pt")
    capsys.readouterr()
    train(cfg, run, resume=True, model_factory=stub, progress=False, evaluate=False)
    assert "predates the options model.render.background_depth" in capsys.readouterr().err
    train(cfg, tmp_path / "ref", model_factory=stub, progress=False, evaluate=False)
    assert _same(_weights(run / "last.pt"), _weights(tmp_path / "ref" / "last.pt"))
    state = load_checkpoint(run / "last.pt")
    state["config"]["model"]["render"]["background_depth"] = "last_boundary"
    save_checkpoint(state, run / "last.pt")
    with pytest.raises(ValueError, match="model differs.*background_depth"):
        train(cfg, run, resume=True, model_factory=stub, progress=False, evaluate=False)


def test_keep_checkpoints(tiny_cfg, tmp_path, stub):
    cfg = tiny_cfg(epochs=3, keep_checkpoints=2, checkpoint_every=1, batch_size=4)
    train(cfg, tmp_path / "r", model_factory=stub, progress=False, evaluate=False)
    assert sorted(p.name for p in (tmp_path / "r").glob("*.pt")) == [
        "epoch_2.pt", "epoch_3.pt", "last.pt"]  # fmt: skip


def test_ctrl_c_saves_last_and_resume_continues(tiny_cfg, tmp_path, stub):
    from stub_model import interrupting

    Interrupted = interrupting(4)
    cfg = tiny_cfg(epochs=2)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "r", model_factory=Interrupted, progress=False, evaluate=False)
    assert load_checkpoint(tmp_path / "r" / "last.pt")["step"] == 3
    train(cfg, tmp_path / "r", resume=True, model_factory=stub, progress=False, evaluate=False)
    train(cfg, tmp_path / "ref", model_factory=stub, progress=False, evaluate=False)
    assert _same(_weights(tmp_path / "r" / "last.pt"), _weights(tmp_path / "ref" / "last.pt"))


def test_checkpoint_failing_mid_save_keeps_the_previous_one(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    save_checkpoint({"model": {"w": torch.ones(3)}, "step": 1}, path)
    real_save = torch.save

    def broken_save(obj, f, *a, **k):
        f.write(b"PK\x03\x04 half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint({"model": {"w": torch.zeros(3)}, "step": 2}, path)
    monkeypatch.setattr(torch, "save", real_save)

    def broken_replace(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint({"model": {"w": torch.zeros(3)}, "step": 3}, path)
    monkeypatch.undo()
    state = load_checkpoint(path)
    assert state["step"] == 1 and torch.equal(state["model"]["w"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]  # no temp files left


def test_checkpoint_of_a_killed_process_stays_loadable(tmp_path):
    """SIGKILL a process that rewrites last.pt in a loop: the file always loads."""
    script = textwrap.dedent(f"""
        import torch, sys
        from mononerd.engine.checkpoint import save_checkpoint
        big = torch.randn(6_000_000)
        for i in range(10_000):
            save_checkpoint({{"model": {{"w": big + i}}, "step": i}}, {str(tmp_path / "last.pt")!r})
            print(i, flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "0"
        time.sleep(0.15)
    finally:
        proc.kill()
        proc.wait()
    state = load_checkpoint(tmp_path / "last.pt")
    w = state["model"]["w"]
    assert w.shape == (6_000_000,) and isinstance(state["step"], int)
    assert torch.isfinite(w).all()


def test_bad_data_is_reported_before_training(tiny_cfg, data_copy, tmp_path, stub, capsys):
    # (a config with data.synthetic would generate the data: these have none)
    with pytest.raises(DataError, match="nowhere not found"):
        train(tiny_cfg(root=tmp_path / "nowhere", synthetic=False), tmp_path / "r",
              model_factory=stub)  # fmt: skip
    cfg = tiny_cfg(root=data_copy, synthetic=False)
    (data_copy / "ImageSets" / "val.txt").unlink()
    with pytest.raises(DataError, match=r"split 'val' not found.*val.txt.*splits there: train"):
        train(cfg, tmp_path / "r", model_factory=stub, progress=False)
    train(cfg, tmp_path / "r", max_steps=1, model_factory=stub, progress=False, evaluate=False)
    (data_copy / "training" / "image_2" / "000002.png").unlink()
    with pytest.raises(KittiFormatError, match=r"train.txt:3: frame '000002': missing .*02.png"):
        train(cfg, tmp_path / "r2", model_factory=stub, progress=False, evaluate=False)
    for p in (data_copy / "training" / "label_2").iterdir():
        p.write_text("Misc 0.00 0 0.1 10 10 50 50 1.5 1.6 4.0 1 1.65 20 0.1\n")
    shutil.copy(data_copy / "training" / "image_2" / "000001.png",
                data_copy / "training" / "image_2" / "000002.png")
    with pytest.raises(DataError, match=r"none of data.classes .*found: Misc"):
        train(cfg, tmp_path / "r3", model_factory=stub, progress=False, evaluate=False)
    # the command line names the problem and returns 1
    cfg_file = tiny_cfg(synthetic=False).source
    rc = main(["train", cfg_file, "--data", str(tmp_path / "nowhere"), "--model", MODEL,
               "--out", str(tmp_path / "r4")])  # fmt: skip
    assert rc == 1
    assert "nowhere" in capsys.readouterr().err
