"""The whole detector: training and eval outputs, learning on a fixed frame, batching."""

from __future__ import annotations

import torch
from conftest import freeze_norm_stats, make_batch, select, tiny_config

from mononerd.config import load_config
from mononerd.data.kitti_format import parse_label_lines
from mononerd.data.kitti_output import kitti_lines
from mononerd.models import MonoNeRD, count_parameters
from mononerd.ops import iou_bev


def _model(cfg, seed=0):
    torch.manual_seed(seed)
    return MonoNeRD(cfg)


def test_training_and_eval_outputs(tiny_data):
    cfg = tiny_config()
    batch = make_batch(cfg, tiny_data)
    model = _model(cfg).train()
    out = model(batch)
    assert out["loss"].dim() == 0 and out["loss"].requires_grad
    assert set(out["losses"]) == {"rgb", "depth", "sdf", "cls", "loc", "dir", "iou"}
    assert all(not v.requires_grad for v in out["losses"].values())
    total = sum(out["losses"].values())
    torch.testing.assert_close(out["loss"].detach(), total, rtol=1e-6, atol=1e-6)
    model.eval()
    with torch.no_grad():
        ev = model(batch)
    assert ev["depth"].shape == (2, 64, 192) and ev["rgb"].shape == (2, 3, 64, 192)
    assert ev["bev_density"].shape == (2, 24, 30)
    for b, det in enumerate(ev["detections"]):
        n = len(det["scores"])
        assert det["boxes_lidar"].shape == (n, 7) and det["labels"].shape == (n,)
        lines = kitti_lines(det["boxes_lidar"], det["scores"], det["labels"], ("Car",),
                            batch["camera"][b])
        assert len(lines) <= n
        anno = parse_label_lines(lines, "<dets>", require_score=True)
        assert set(anno["name"]) <= {"Car"}


def test_one_step_lowers_the_loss(tiny_data):
    cfg = tiny_config(**{"model.frustum.jitter": False})
    batch = make_batch(cfg, tiny_data)
    model = _model(cfg).train()
    freeze_norm_stats(model)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    before = model(batch)["loss"]
    before.backward()
    opt.step()
    with torch.no_grad():
        after = model(batch)["loss"]
    assert float(after) < float(before.detach())


def test_overfitting_one_frame_recovers_its_boxes(tiny_data):
    """A few dozen AdamW steps on one frame: the detections after post-processing match
    the frame's ground-truth boxes (BEV IoU > 0.5)."""
    cfg = tiny_config(**{"model.frustum.jitter": False, "model.head.score_threshold": 0.3})
    batch = make_batch(cfg, tiny_data, ids=("000000",))
    gt = batch["gt_boxes_lidar"][0][batch["gt_mask"][0]]
    grid = cfg.model.voxel
    inside = ((gt[:, 0] > grid.x[0]) & (gt[:, 0] < grid.x[1]) & (gt[:, 1] > grid.y[0])
              & (gt[:, 1] < grid.y[1]))
    gt = gt[inside]
    assert len(gt) >= 1
    model = _model(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(60):
        opt.zero_grad()
        model(batch)["loss"].backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        det = model(batch)["detections"][0]
    assert len(det["scores"]) >= 1
    iou = iou_bev(det["boxes_lidar"].double(), gt.double())
    assert (iou.max(dim=0).values > 0.5).all(), iou


def test_batch_of_two_equals_two_batches_of_one(tiny_data):
    """Eval: the same detections, depth and RGB per frame. Training: the same rendering
    losses (mean over frames) and the detection loss relation of the head (one shared
    positive-anchor normaliser, as the authors' multi-GPU training)."""
    cfg = tiny_config(**{"model.frustum.jitter": False})
    batch = make_batch(cfg, tiny_data)
    model = _model(cfg).eval()
    with torch.no_grad():
        both = model(batch)
        singles = [model(select(batch, i)) for i in range(2)]
    for i, one in enumerate(singles):
        torch.testing.assert_close(both["depth"][i : i + 1], one["depth"], rtol=1e-4, atol=1e-3)
        torch.testing.assert_close(both["rgb"][i : i + 1], one["rgb"], rtol=1e-4, atol=1e-5)
        a, b = both["detections"][i], one["detections"][0]
        torch.testing.assert_close(a["scores"], b["scores"], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(a["boxes_lidar"], b["boxes_lidar"], rtol=1e-4, atol=1e-4)
        la = kitti_lines(a["boxes_lidar"], a["scores"], a["labels"], ("Car",),
                         batch["camera"][i])
        lb = kitti_lines(b["boxes_lidar"], b["scores"], b["labels"], ("Car",),
                         select(batch, i)["camera"][0])
        assert la == lb or len(la) == len(lb)
    model.train()
    freeze_norm_stats(model)
    two = model(batch)["losses"]
    ones = [model(select(batch, i))["losses"] for i in range(2)]
    for k in ("rgb", "depth", "sdf"):
        torch.testing.assert_close(two[k], 0.5 * (ones[0][k] + ones[1][k]), rtol=1e-4, atol=1e-6)


class _StandInTeacher(torch.nn.Module):
    """A LiDAR-teacher stand-in: fixed random features of the student's shapes."""

    def __init__(self, bev_shape, volume_shape):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.register_buffer("bev", torch.randn(bev_shape, generator=g))
        self.register_buffer("volume", torch.randn(volume_shape, generator=g))

    def forward(self, batch):
        B = batch["image"].shape[0]
        return {"bev": self.bev.expand(B, *self.bev.shape[1:]),
                "volume": self.volume.expand(B, *self.volume.shape[1:])}


def test_feature_imitation_of_a_teacher(tiny_data):
    import pytest

    cfg = tiny_config(**{"model.loss.imitation": 1.0})
    lone = MonoNeRD(cfg).train()  # builds (a checkpoint loads for eval), cannot train
    with pytest.raises(ValueError, match="needs a teacher"):
        lone(make_batch(cfg, tiny_data))
    nz, ny, nx = 4 // 4, 24, 30  # the tiny grid: 4 heights pooled by 4, 24 x 30 cells
    teacher = _StandInTeacher((1, 32, ny, nx), (1, 8, nz, ny, nx))
    torch.manual_seed(0)
    model = MonoNeRD(cfg, teacher=teacher).train()
    assert not any(k.startswith("_teacher") for k in model.state_dict())
    extra = sum(p.numel() for n, p in model.named_parameters() if n.startswith("imitation"))
    assert extra == (32 * 32 + 32) + (8 * 8 + 8)  # the two 1x1 adapters
    batch = make_batch(cfg, tiny_data)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    first = None
    for _ in range(5):
        out = model(batch)
        assert "imitation" in out["losses"] and float(out["losses"]["imitation"]) > 0
        first = float(out["losses"]["imitation"]) if first is None else first
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    assert float(model(batch)["losses"]["imitation"]) < first
    assert teacher.bev.grad is None


def test_models_do_not_import_the_data_layer():
    """The detector returns boxes, scores and labels; file formats (KITTI lines) are the
    data layer's: no module of mononerd.models imports mononerd.data, even lazily."""
    import ast
    from pathlib import Path

    import mononerd.models

    for path in Path(mononerd.models.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n == "mononerd.data" or n.startswith("mononerd.data.")
                           for n in names), f"{path.name} imports {names}"


def test_parameter_counts_match_the_authors(capsys):
    """The authors' KITTI model, counted by instantiating their modules (reference notes)."""
    counts = count_parameters(MonoNeRD(load_config("kitti")))
    print(counts)
    assert counts == {"backbone": 4_006_720, "neck": 378_400, "frustum": 2_240, "f1": 83_905,
                      "f2": 2_592, "beta": 1, "voxel_conv": 27_680, "bev": 830_976,
                      "head": 183_368, "total": 5_515_882}
    cat = count_parameters(MonoNeRD(load_config("ablations/table4_cat")))
    assert cat["frustum"] == (3 * 32 + 32) + (32 * 32 + 32) + (64 * 32 * 27 + 32)


def test_info_params_command(capsys):
    from mononerd.cli import main

    assert main(["info", "--params", "kitti", "--json"]) == 0
    import json

    counts = json.loads(capsys.readouterr().out)
    assert counts["total"] == 5_515_882 and counts["neck"] == 378_400
