"""Teacher conveniences: the trainer's message names --teacher-ckpt; `mononerd info
--params` counts a LiDAR-teacher config's LidarTeacher."""

from __future__ import annotations

import json

import pytest
from conftest import write_config

from mononerd.config import load_config


def test_imitation_without_a_teacher_names_teacher_ckpt(synth_root, tmp_path):
    from mononerd.engine.trainer import train

    cfg = load_config(write_config(tmp_path / "c.yaml", synth_root))
    cfg.model.loss.imitation = 1.0
    with pytest.raises(ValueError, match=r"--teacher-ckpt RUN/last.pt .*--teacher MODULE:NAME"):
        train(cfg, tmp_path / "run", max_steps=1, progress=False, evaluate=False)


def test_info_params_counts_the_lidar_teacher(capsys):
    from mononerd.cli import main
    from mononerd.models import LidarTeacher

    assert main(["info", "--params", "kitti_teacher", "--json"]) == 0
    counts = json.loads(capsys.readouterr().out)
    teacher = LidarTeacher(load_config("kitti_teacher"))
    assert counts["total"] == sum(p.numel() for p in teacher.parameters())
    assert {"stages", "conv_out", "bev", "head"} <= set(counts) and "frustum" not in counts
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
    assert main(["info", "--params", "kitti", "--json"]) == 0  # the student as before
    assert json.loads(capsys.readouterr().out)["total"] == 5_515_882
