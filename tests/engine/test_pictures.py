"""The frame pictures: ground truth and detections in different colours, detections
below the drawn score threshold left out, the threshold in the title, colour by score."""

from __future__ import annotations

import matplotlib
import numpy as np
import pytest
import torch

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from mononerd.config import load_config  # noqa: E402
from mononerd.engine import pictures  # noqa: E402
from mononerd.geometry import Camera, boxes_cam_to_lidar  # noqa: E402

P2 = np.array([[180.0, 0.0, 160.0, 0.0], [0.0, 180.0, 48.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
GT = np.array([[-3.0, 1.6, 15.0, 1.5, 1.6, 3.9, 0.3],     # x, y, z (bottom), h, w, l, ry
               [4.0, 1.6, 25.0, 1.5, 1.6, 3.9, -1.2]])  # fmt: skip
SCORES = [0.92, 0.55, 0.31, 0.29, 0.12]  # the last two are below the drawn 0.3


def frame():
    dets = np.concatenate([GT, GT, GT[:1]])[: len(SCORES)].copy()
    dets[:, 0] += np.linspace(-0.5, 0.5, len(SCORES))
    lidar = boxes_cam_to_lidar(dets)
    sample = {
        "camera": Camera.stack([Camera.from_preprocessing(P2, None, 0, 0, 1.0, (96, 320),
                                                          (96, 320))]),
        "image_raw": torch.rand(1, 3, 96, 320),
        "num_gt": torch.tensor([2]),
        "gt_boxes_cam": torch.from_numpy(GT)[None].float(),
        "gt_boxes_lidar": torch.from_numpy(boxes_cam_to_lidar(GT))[None].float(),
        "gt_names": [["Car", "Car"]],
    }
    output = {
        "detections": [{"boxes_lidar": torch.from_numpy(lidar).float(),
                        "scores": torch.tensor(SCORES),
                        "labels": torch.zeros(5, dtype=torch.long)}],
        "bev_density": torch.rand(1, 80, 80), "depth": None, "rgb": None,
    }  # fmt: skip
    return sample, output


@pytest.fixture
def figures(monkeypatch, tmp_path):
    """The figures save_frame_pictures draws, by kind (kept open)."""
    kept = {}
    saved = plt.Figure.savefig

    def savefig(fig, path, *a, **kw):
        kept[str(path).rsplit("_", 1)[-1][:-4]] = fig
        return saved(fig, path, *a, **kw)

    close = plt.close
    monkeypatch.setattr(plt.Figure, "savefig", savefig)
    monkeypatch.setattr(plt, "close", lambda fig=None: None)
    cfg = load_config("kitti")  # three classes: labels name the class
    sample, output = frame()
    paths = pictures.save_frame_pictures(tmp_path, "000001", sample, output, cfg)
    assert set(paths) == {"boxes", "bev", "density"}
    yield kept
    for fig in kept.values():
        close(fig)


def _lines(ax):
    solid = [ln for ln in ax.get_lines() if ln.get_linestyle() == "-"]
    dashed = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
    return solid, dashed


def test_bev_colours_threshold_and_title(figures):
    ax = figures["bev"].axes[0]
    solid, dashed = _lines(ax)
    assert len(dashed) == 2 * len(GT)            # outline + heading per GT box
    assert {ln.get_color() for ln in dashed} == {pictures.GT_COLOUR}
    assert len(solid) == 2 * 3                   # the 3 detections with score >= 0.3
    cmap = matplotlib.colormaps[pictures.SCORE_CMAP]
    norm = matplotlib.colors.Normalize(pictures.DRAW_SCORE, 1.0)
    want = {matplotlib.colors.to_hex(cmap(norm(s))) for s in SCORES[:3]}
    assert {ln.get_color() for ln in solid} == want
    assert pictures.GT_COLOUR not in want
    assert ">= 0.30" in ax.get_title() and "3 of 5 detections" in ax.get_title()
    labels = sorted(t.get_text() for t in ax.texts)
    assert labels == ["Car 0.31", "Car 0.55", "Car 0.92"]  # two classes: name and score
    assert len(figures["bev"].axes) == 2                     # the score colour bar
    assert ax.get_legend() is not None


def test_image_colours_threshold_and_title(figures):
    ax = figures["boxes"].axes[0]
    solid, dashed = _lines(ax)
    assert {ln.get_color() for ln in dashed} == {pictures.GT_COLOUR}
    assert len(dashed) == 12 * len(GT)
    assert len(solid) == 12 * 3 and pictures.GT_COLOUR not in {ln.get_color() for ln in solid}
    assert ">= 0.30" in ax.get_title()
    assert sorted(t.get_text() for t in ax.texts) == ["Car 0.31", "Car 0.55", "Car 0.92"]


def test_min_score_argument(tmp_path, monkeypatch):
    kept, close = [], plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: kept.append(fig))
    sample, output = frame()
    pictures.save_frame_pictures(tmp_path, "x", sample, output, load_config("synthetic"),
                                 min_score=0.1)  # fmt: skip
    bev = next(f for f in kept if "bird" in f.axes[0].get_title()).axes[0]
    assert ">= 0.10" in bev.get_title() and "5 of 5" in bev.get_title()
    assert len(bev.texts) == 0  # one class: the colour bar gives the score, no labels
    for fig in kept:
        close(fig)
