"""Smoke test of the real detector through the engine (skipped while
``mononerd.models.MonoNeRD`` cannot be imported)."""

from __future__ import annotations

import pytest
from conftest import SYNTH

try:
    from mononerd.models import MonoNeRD
except Exception:  # the detector is not there (yet)
    MonoNeRD = None

# the `synthetic` config shrunk to a smoke test; adjust with the model
SHRINK = {
    "train.batch_size": 1,
    "train.epochs": 1,
    "train.workers": 0,
    "train.eval_every": 0,
    "data.crop_height": None,
    "model.frustum.num_planes": 16,
}


@pytest.mark.slow
@pytest.mark.skipif(MonoNeRD is None, reason="mononerd.models.MonoNeRD cannot be imported")
def test_real_model_trains_resumes_and_evaluates(synth_root, tmp_path):
    from mononerd.config import load_config, shipped_configs
    from mononerd.engine.trainer import train

    name = "synthetic" if "synthetic" in shipped_configs() else "kitti"
    cfg = load_config(name, **SHRINK, **{"data.root": str(synth_root),
                                         "data.synthetic": dict(SYNTH)})  # fmt: skip
    res = train(cfg, tmp_path / "run", max_steps=1, device="cpu", progress=False,
                evaluate=False)  # fmt: skip
    assert res["step"] == 1
    res = train(cfg, tmp_path / "run", max_steps=2, resume=True, device="cpu", progress=False)
    assert res["step"] == 2 and res["eval"]["kitti"] is not None
    assert res["eval"]["depth_mae"] is not None


@pytest.mark.slow
@pytest.mark.skipif(MonoNeRD is None, reason="mononerd.models.MonoNeRD cannot be imported")
def test_real_demo_quick_end_to_end(tmp_path):
    """`mononerd demo --quick` as a user runs it: the shipped synthetic config with the
    quick overrides, the real detector, data generated into an empty folder."""
    import json

    from mononerd.cli import main

    out = tmp_path / "report"
    assert main(["demo", "--quick", "--out", str(out), "--data", str(tmp_path / "data"),
                 "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"trained", "untrained", "depth_mae", "train_seconds"} <= set(metrics)
    assert set(metrics["trained"]["Car@loose"]["bev"]["R40"]) == {"easy", "moderate", "hard"}
    assert all(v > 0 for v in metrics["depth_mae"].values())
    assert (out / "index.html").is_file() and (out / "loss.png").is_file()


@pytest.mark.slow
@pytest.mark.skipif(MonoNeRD is None, reason="mononerd.models.MonoNeRD cannot be imported")
def test_real_demo_quick_full_recipe(tmp_path, monkeypatch):
    """`mononerd demo --quick --recipe full`: the teacher, then the two students on the
    same data and steps; the second one imitates the teacher and trains the 2D head, and
    the report shows the untrained model, both students and the teacher side by side."""
    import json
    import re

    from mononerd.cli import main
    from mononerd.engine import demo

    monkeypatch.setattr(demo, "QUICK_PICTURES", 1)
    out = tmp_path / "report"
    assert main(["demo", "--quick", "--recipe", "full", "--out", str(out), "--data",
                 str(tmp_path / "data"), "--quiet"]) == 0  # fmt: skip
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["recipe"] == "full"
    assert metrics["steps"] == metrics["full"]["steps"] == metrics["teacher"]["steps"] == 12
    for res in (metrics["trained"], metrics["full"]["trained"], metrics["teacher"]["trained"]):
        assert set(res["Car@loose"]["bev"]["R40"]) == {"easy", "moderate", "hard"}
    assert metrics["full"]["depth_mae"] > 0
    assert set(metrics["phase_seconds"]) == {"data", "untrained", "teacher", "student",
                                             "student_full", "pictures"}  # fmt: skip
    # the second student trained with both switched on, the first with neither
    logs = {run: [json.loads(x) for x in (out / run / "log.jsonl").read_text().splitlines()]
            for run in ("run", "run_full", "teacher")}  # fmt: skip
    steps = {run: [r for r in recs if "loss" in r and "eval" not in r]
             for run, recs in logs.items()}  # fmt: skip
    full_terms, plain_terms = set(steps["run_full"][-1]), set(steps["run"][-1])
    assert {"imitation", "aux_2d"} <= full_terms, full_terms
    assert not {"imitation", "aux_2d"} & plain_terms, plain_terms
    table = (out / "ap_table.txt").read_text()
    for title in ("# student\n", "# student + imitation + 2D head\n", "# LiDAR teacher\n",
                  "# untrained\n"):
        assert title in table
    page = (out / "index.html").read_text()
    assert "<th>student</th><th>student + imitation + 2D head</th><th>LiDAR teacher</th>" in page
    links = re.findall(r'(?:src|href)="([^"]+)"', page)
    assert "loss_full.png" in links and any(x.startswith("pictures_full/") for x in links)
    for link in links:
        assert (out / link).is_file(), link


@pytest.mark.slow
@pytest.mark.skipif(MonoNeRD is None, reason="mononerd.models.MonoNeRD cannot be imported")
def test_train_with_a_teacher_from_the_command_line(synth_root, tmp_path, capsys):
    """``mononerd train --teacher MODULE:NAME`` trains with feature imitation; without
    the flag it is a clear error; the checkpoint (no teacher inside) evaluates without
    one."""
    import yaml

    from mononerd.cli import main
    from mononerd.config import config_to_dict, load_config
    from mononerd.engine.checkpoint import load_checkpoint
    from mononerd.engine.evaluate import evaluate_checkpoint

    cfg = load_config("synthetic", **SHRINK, **{"data.root": str(synth_root),
                                                "data.synthetic": dict(SYNTH),
                                                "model.loss.imitation": 1.0})  # fmt: skip
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(config_to_dict(cfg)))
    run = tmp_path / "run"
    args = ["train", str(path), "--out", str(run), "--max-steps", "1", "--no-eval", "--quiet",
            "--device", "cpu"]
    assert main(args) == 1
    assert "needs a LiDAR teacher" in capsys.readouterr().err
    assert main(args + ["--teacher", "stub_model:stand_in_teacher"]) == 0
    state = load_checkpoint(run / "last.pt", map_location="cpu")
    assert not any("teacher" in k for k in state["model"])
    assert any(k.startswith("imitation_bev") for k in state["model"])
    res = evaluate_checkpoint(run / "last.pt", device="cpu", progress=False)
    assert res["kitti"] is not None
