"""mononerd eval / infer / demo with the stand-in model (CPU)."""

from __future__ import annotations

import json
import re

import pytest
from PIL import Image

from mononerd.cli import main
from mononerd.engine.trainer import train
from mononerd.eval.kitti import format_results

MODEL = "stub_model:StubModel"


@pytest.fixture
def trained(tiny_cfg, tmp_path, stub, capsys):
    """A 1-epoch run evaluated at its end; (cfg, run folder, result, printed text)."""
    cfg = tiny_cfg(epochs=1)
    res = train(cfg, tmp_path / "run", model_factory=stub, progress=False)
    return cfg, tmp_path / "run", res, capsys.readouterr().out


def test_eval_of_the_checkpoint_reproduces_the_ap_printed_after_training(
    trained, tmp_path, capsys, synth_root
):
    cfg, run, res, printed = trained
    table = format_results(res["eval"]["kitti"])
    assert table in printed and "depth MAE" in printed
    aps = [v for t in res["eval"]["kitti"].values() for m in t.values() for r in m.values()
           for v in r.values()]  # fmt: skip
    assert max(aps) > 0  # not a table of zeros
    out = tmp_path / "ev"
    argv = ["eval", cfg.source, "--ckpt", str(run / "last.pt"), "--out", str(out),
            "--model", MODEL, "--device", "cpu", "--workers", "0"]  # fmt: skip
    assert main(argv) == 0
    assert table in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics == res["eval"]["kitti"]  # exactly the eval-kitti layout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["depth_mae"] == pytest.approx(res["eval"]["depth_mae"], rel=1e-12)
    assert summary["depth_mae"] > 0 and summary["frames"] == 4
    # the files are what eval-kitti reads; pointing it at OUT instead of OUT/data fails loudly
    val = synth_root / "ImageSets" / "val.txt"
    labels = synth_root / "training" / "label_2"
    kj = tmp_path / "k.json"
    assert main(["eval-kitti", "--label-dir", str(labels), "--det-dir", str(out / "data"),
                 "--split-file", str(val), "--json", str(kj)]) == 0  # fmt: skip
    assert json.loads(kj.read_text()) == metrics
    capsys.readouterr()
    assert main(["eval-kitti", "--label-dir", str(labels), "--det-dir", str(out),
                 "--split-file", str(val)]) == 1  # fmt: skip
    assert "data/ subfolder" in capsys.readouterr().err


def test_infer_single_image_and_dataset_frames(trained, tmp_path, synth_root):
    cfg, run, res, _ = trained
    img = synth_root / "training" / "image_2" / "000005.png"
    calib = synth_root / "training" / "calib" / "000005.txt"
    out = tmp_path / "one"
    assert main(["infer", "--ckpt", str(run / "last.pt"), "--image", str(img), "--calib",
                 str(calib), "--out", str(out), "--model", MODEL, "--device", "cpu"]) == 0
    assert (out / "000005.txt").is_file()
    for kind in ("boxes", "bev", "depth", "rgb", "density"):
        with Image.open(out / f"000005_{kind}.png") as im:
            assert im.size[0] > 100 and im.size[1] > 100
    out2 = tmp_path / "ids"
    assert main(["infer", "--ckpt", str(run / "last.pt"), "--data", str(synth_root), "--ids",
                 "000004", "000006", "--out", str(out2), "--model", MODEL, "--device", "cpu",
                 "--no-pictures"]) == 0  # fmt: skip
    for fid in ("000004", "000006"):  # the same detections as the evaluation's files
        expect = (run / "eval" / "data" / f"{fid}.txt").read_text()
        assert (out2 / f"{fid}.txt").read_text() == expect
    assert (out2 / "000004.txt").read_text().strip()  # labels -> the stand-in detects
    assert main(["infer", "--ckpt", str(run / "last.pt"), "--image", str(img)]) == 2


def test_demo_quick_end_to_end(tiny_cfg, tmp_path, synth_root, monkeypatch, capsys):
    from mononerd.engine import demo

    monkeypatch.setattr(demo, "QUICK_OVERRIDES", {"train.epochs": 1, "train.eval_every": 0,
                                                  "train.checkpoint_every": 0})  # fmt: skip
    monkeypatch.setattr(demo, "QUICK_PICTURES", 1)
    cfg = tiny_cfg()
    out = tmp_path / "report"
    argv = ["demo", "--quick", "--config", cfg.source, "--data", str(synth_root), "--out",
            str(out), "--model", MODEL, "--device", "cpu", "--workers", "0", "--quiet"]
    assert main(argv) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("trained", "untrained"):
        assert {"Car", "Car@loose", "Pedestrian", "Cyclist@loose"} <= set(metrics[key])
        assert set(metrics[key]["Car"]["bev"]["R40"]) == {"easy", "moderate", "hard"}
    assert set(metrics["depth_mae"]) == {"untrained", "trained"}
    assert all(v > 0 for v in metrics["depth_mae"].values())
    assert metrics["train_seconds"] > 0 and metrics["steps"] == 2
    assert "Car AP_R40@0.70, 0.70, 0.70:" in (out / "ap_table.txt").read_text()
    page = (out / "index.html").read_text()
    links = re.findall(r'(?:src|href)="([^"]+)"', page)
    assert "loss.png" in links and any(x.endswith("_bev.png") for x in links)
    for link in links:
        assert not link.startswith("/") and (out / link).is_file(), link
    with Image.open(out / "loss.png") as im:
        assert im.size[0] > 200


def test_demo_needs_a_config_that_exists(tmp_path, capsys):
    assert main(["demo", "--config", str(tmp_path / "nope.yaml"), "--out", str(tmp_path)]) == 1
    assert "nope.yaml" in capsys.readouterr().err


def test_demo_config_schedules():
    """The full recipe's schedules; ``--epochs`` scales their LR decays; ``--quick``
    replaces them."""
    from mononerd.engine.demo import FULL_RECIPE, demo_config

    sched = FULL_RECIPE["student_schedule"]
    cfg = demo_config("synthetic", schedule=sched)
    assert cfg.train.epochs == sched["train.epochs"]
    assert list(cfg.train.decay_epochs) == sched["train.decay_epochs"]
    cfg = demo_config("synthetic", epochs=2 * sched["train.epochs"], schedule=sched)
    assert list(cfg.train.decay_epochs) == [2 * e for e in sched["train.decay_epochs"]]
    quick = demo_config("synthetic", quick=True, schedule=sched)
    assert quick.train.epochs == 2 and str(quick.data.root).endswith("-quick")
    assert demo_config("synthetic").train.epochs == 30  # the plain demo keeps its config


def test_demo_refuses_an_unknown_recipe(tmp_path):
    from mononerd.engine.demo import run_demo

    with pytest.raises(ValueError, match=r"recipe must be one of \('plain', 'full'\)"):
        run_demo(tmp_path, recipe="fast")
    assert not any(tmp_path.iterdir())  # nothing written
