"""The built-in LiDAR teacher (mononerd.models.LidarTeacher): the voxel mean, feature
shapes equal to the student's, learning, eval output, and its checkpoint as the
imitation teacher of the student (in Python and through `mononerd train`/`eval`)."""

from __future__ import annotations

import pytest
import torch
import yaml
from conftest import make_batch, tiny_config

from mononerd.config import config_to_dict
from mononerd.data.kitti_output import kitti_lines
from mononerd.engine.checkpoint import save_checkpoint
from mononerd.engine.model import build_model, checkpoint_teacher, teacher_factory
from mononerd.models import LidarTeacher, MonoNeRD
from mononerd.models.teacher import mean_voxel_features
from mononerd.ops import VoxelGrid

TEACHER = {"model.kind": "lidar_teacher", "model.lidar_teacher.widths": [4, 4, 8, 8, 8],
           "model.lidar_teacher.blocks": [1, 1, 1, 1, 1], "model.lidar_teacher.norm_momentum": 0.1,
           "model.bev.gn": False, "model.head.gn": False, "train.lr": 0.01}


def teacher_config(**overrides):
    return tiny_config(**{**TEACHER, **overrides})


def test_mean_voxel_features_by_hand():
    grid = VoxelGrid(x=(0.0, 4.0), y=(-2.0, 2.0), z=(-1.0, 1.0), voxel_size=1.0)  # 2 x 4 x 4
    # camera-rect (x right, y down, z forward) + reflectance; pseudo-LiDAR = (z, -x, -y)
    pts = torch.tensor([[[-0.5, -0.5, 0.5, 1.0],     # lidar (0.5, 0.5, 0.5): voxel z1 y2 x0
                         [-0.1, -0.9, 0.9, 3.0],     # lidar (0.9, 0.1, 0.9): same voxel
                         [1.5, 0.5, 3.5, 5.0],       # lidar (3.5, -1.5, -0.5): z0 y0 x3
                         [0.0, 0.0, 9.0, 7.0],       # outside (x = 9)
                         [-0.5, -0.5, 0.5, 9.0]]])   # masked out
    mask = torch.tensor([[True, True, True, True, False]])
    out = mean_voxel_features(pts, mask, grid, 4)
    assert out.shape == (1, 4, 2, 4, 4)
    torch.testing.assert_close(out[0, :, 1, 2, 0], torch.tensor([0.7, 0.3, 0.7, 2.0]))
    torch.testing.assert_close(out[0, :, 0, 0, 3], torch.tensor([3.5, -1.5, -0.5, 5.0]))
    assert int((out.abs().sum(1) > 0).sum()) == 2
    assert mean_voxel_features(pts, mask, grid, 3).shape[1] == 3
    with pytest.raises(ValueError, match="points_mask"):
        mean_voxel_features(pts, mask[:, :2], grid)


def test_features_have_the_students_shapes(tiny_data, one_thread):
    cfg = tiny_config()
    student = MonoNeRD(cfg).eval()
    teacher = LidarTeacher(teacher_config()).eval()
    batch = make_batch(cfg, tiny_data)
    with torch.no_grad():
        volume = student.representation(batch)["volume"]
        bev = student.bev(volume)
        feats = teacher.features(batch)
    assert feats["volume"].shape == volume.shape
    assert feats["bev"].shape == bev.shape
    assert (feats["volume"] != 0).any()
    assert build_model(teacher_config()).__class__ is LidarTeacher


def test_config_checks():
    with pytest.raises(ValueError, match="z_strides"):
        teacher_config(**{"model.lidar_teacher.z_strides": [1, 1, 2, 1, 1]})
    with pytest.raises(ValueError, match="same length"):
        teacher_config(**{"model.lidar_teacher.blocks": [1, 1]})
    with pytest.raises(ValueError, match="imitation"):
        teacher_config(**{"model.loss.imitation": 1.0})
    with pytest.raises(ValueError, match="model.kind"):
        teacher_config(**{"model.kind": "lidar"})
    with pytest.raises(ValueError, match="multiple of 4"):
        LidarTeacher(teacher_config(**{"model.voxel.z": [-3.0, 2.0]}))


def _train(model, batch, steps, lr=0.01):
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)
    losses = []
    model.train()
    for _ in range(steps):
        out = model(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(float(out["loss"].detach()))
    return losses, out


def test_training_reduces_the_loss_and_eval_gives_detections(tiny_data, one_thread):
    torch.manual_seed(0)
    cfg = teacher_config(**{"model.head.score_threshold": 0.0})
    teacher = LidarTeacher(cfg)
    batch = make_batch(cfg, tiny_data)
    losses, out = _train(teacher, batch, 12)
    assert set(out["losses"]) == {"cls", "loc", "dir", "iou"}
    assert sum(losses[-3:]) / 3 < 0.7 * sum(losses[:3]) / 3, losses
    teacher.eval()
    with torch.no_grad():
        res = teacher(batch)
    assert len(res["detections"]) == 2 and res["depth"] is None
    det = res["detections"][0]
    assert det["boxes_lidar"].shape[1] == 7 and len(det["scores"]) > 0
    lines = kitti_lines(det["boxes_lidar"], det["scores"], det["labels"], cfg.data.classes,
                        batch["camera"][0])
    assert 0 < len(lines) <= len(det["scores"])  # boxes outside the image: none
    assert lines[0].startswith("Car ")
    teacher.features_only = True
    with torch.no_grad():
        assert set(teacher(batch)) == {"bev", "volume"}


def test_checkpoint_teacher_drives_the_students_imitation(tiny_data, tmp_path, one_thread):
    torch.manual_seed(0)
    tcfg = teacher_config()
    trained = LidarTeacher(tcfg)
    batch = make_batch(tcfg, tiny_data)
    _train(trained, batch, 3)
    ckpt = save_checkpoint({"model": trained.state_dict(), "config": config_to_dict(tcfg)},
                           tmp_path / "teacher.pt")
    scfg = tiny_config(**{"model.loss.imitation": 1.0})
    teacher = checkpoint_teacher(ckpt)(scfg).eval()
    assert teacher.features_only
    trained.eval()
    with torch.no_grad():
        torch.testing.assert_close(teacher(batch)["bev"], trained.features(batch)["bev"])
    student = MonoNeRD(scfg, teacher=teacher)
    before = [p.detach().clone() for p in student.imitation_bev.parameters()]
    losses, out = _train(student, batch, 2, lr=1e-3)
    assert float(out["losses"]["imitation"]) > 0
    assert all(torch.isfinite(torch.tensor(losses)))
    assert any(not torch.equal(a, b) for a, b in zip(before, student.imitation_bev.parameters()))
    # a student of another width, a student checkpoint, both options at once: clear errors
    with pytest.raises(ValueError, match="do not fit the student"):
        checkpoint_teacher(ckpt)(tiny_config(**{"model.channels": 16}))
    student_ckpt = save_checkpoint({"model": student.state_dict(), "config": config_to_dict(scfg)},
                                   tmp_path / "student.pt")
    with pytest.raises(ValueError, match="not a LiDAR teacher"):
        checkpoint_teacher(student_ckpt)(scfg)
    with pytest.raises(ValueError, match="not both"):
        teacher_factory("a:b", ckpt)
    assert teacher_factory("a:b", None) == "a:b" and teacher_factory(None, None) is None


def _write(cfg, path):
    path.write_text(yaml.safe_dump(config_to_dict(cfg)))
    return str(path)


def test_train_and_eval_from_the_command_line(tiny_data, tmp_path, one_thread):
    """`mononerd train` trains the teacher config, `mononerd eval` evaluates it, and
    `mononerd train --teacher-ckpt` trains the student with it."""
    from mononerd.cli import main

    run_cfg = {"data.root": str(tiny_data), "train.workers": 0, "train.batch_size": 2,
               "train.epochs": 1}
    tpath = _write(teacher_config(**run_cfg), tmp_path / "teacher.yaml")
    assert main(["train", tpath, "--out", str(tmp_path / "t"), "--max-steps", "1", "--no-eval",
                 "--quiet"]) == 0
    ckpt = tmp_path / "t" / "last.pt"
    assert main(["eval", tpath, "--ckpt", str(ckpt), "--out", str(tmp_path / "e")]) == 0
    assert (tmp_path / "e" / "summary.json").is_file()
    spath = _write(tiny_config(**run_cfg, **{"model.loss.imitation": 1.0}),
                   tmp_path / "student.yaml")
    assert main(["train", spath, "--out", str(tmp_path / "s"), "--max-steps", "1", "--no-eval",
                 "--quiet", "--teacher-ckpt", str(ckpt)]) == 0
    log = (tmp_path / "s" / "log.jsonl").read_text()
    assert "imitation" in log
