"""Train and evaluate on converted Waymo data: synthetic scenes written as Waymo
segments (train and val), ``convert-waymo``, ``train``, ``eval`` with the Waymo metrics.

Needs TensorFlow and ``waymo-open-dataset`` for the conversion (skipped without them)."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest
import torch
from conftest import write_config

from mononerd.cli import main

MODEL = "stub_model:StubModel"
CFG = dict(size=(160, 528), objects=(5, 8), pedestrians=True, lidar_azimuths=900)


@pytest.fixture(scope="module")
def waymo_root(tmp_path_factory):
    """A converted dataset: a 4-frame train segment (every 2nd frame kept: 2 frames) and
    a 3-frame val segment of other scenes."""
    pytest.importorskip("tensorflow")
    pytest.importorskip("waymo_open_dataset")
    from mononerd.data.synthetic_waymo import write_segment

    base = tmp_path_factory.mktemp("waymo_run")
    train_seg, val_seg = base / "train.tfrecord", base / "val.tfrecord"
    write_segment(train_seg, 4, seed=11, name="train_segment", **CFG)
    write_segment(val_seg, 3, seed=11, start=10, name="val_segment", **CFG)
    root = base / "data"
    assert main(["convert-waymo", str(train_seg), "--out", str(root), "--split", "train",
                 "--every", "2", "--quiet"]) == 0  # fmt: skip
    assert main(["convert-waymo", str(val_seg), "--out", str(root), "--split", "val",
                 "--quiet"]) == 0  # fmt: skip
    return root


def test_train_and_eval_with_the_waymo_metrics(waymo_root, tmp_path, capsys, stub):
    from mononerd.config import load_config
    from mononerd.engine.trainer import train
    from mononerd.eval.waymo import evaluate, format_table

    cfg = load_config(write_config(tmp_path / "cfg.yaml", waymo_root, synthetic=False,
                                   epochs=1, batch_size=1))  # fmt: skip
    res = train(cfg, tmp_path / "run", model_factory=stub, progress=False)
    waymo = res["eval"]["waymo"]
    assert set(waymo) == {"Vehicle", "Pedestrian", "Cyclist"}
    # the stand-in detects the labelled boxes shifted by ~0.17 m: back in the vehicle
    # frame they overlap the sidecar's boxes, so vehicles are found at IoU 0.5
    assert waymo["Vehicle"]["iou_0.5"]["LEVEL_2"]["ALL"]["AP"] > 0.8
    assert waymo["Vehicle"]["iou_0.5"]["LEVEL_2"]["ALL"]["APH"] > 0.8
    capsys.readouterr()
    out = tmp_path / "ev"
    assert main(["eval", str(cfg.source), "--ckpt", str(tmp_path / "run" / "last.pt"),
                 "--out", str(out), "--model", MODEL, "--device", "cpu",
                 "--workers", "0"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert format_table(waymo) in printed and "Vehicle (IoU = 0.7)" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics == json.loads(json.dumps(waymo))  # eval-waymo --json's layout
    assert json.loads((out / "summary.json").read_text())["waymo"] == metrics
    with gzip.open(out / "waymo_frames.json.gz", "rt") as f:
        frames = json.load(f)["frames"]
    assert [f["frame_id"] for f in frames] == [f"val_segment_{i:03d}" for i in range(3)]
    assert all(len(f.get("pred_boxes", [])) == len(f.get("gt_boxes", [])) for f in frames)
    assert evaluate(frames) == waymo  # the frames file reproduces the metrics
    # and eval-waymo reads it
    assert main(["eval-waymo", str(out / "waymo_frames.json.gz")]) == 0
    assert format_table(waymo) in capsys.readouterr().out


def test_the_waymo_frames_are_vehicle_frame_ground_truth(waymo_root):
    """The GT of the eval frames is the sidecars' vehicle-frame boxes, the predictions of a
    perfect detector (the label lines themselves) land on them."""
    from mononerd.data.kitti_format import read_label_file
    from mononerd.data.waymo import read_sidecar
    from mononerd.engine.waymo_eval import detection_frames
    from mononerd.eval.waymo import evaluate

    ids = (waymo_root / "ImageSets" / "val.txt").read_text().split()
    annos = []
    for fid in ids:
        a = read_label_file(waymo_root / "training" / "label_2" / f"{fid}.txt")
        a["score"] = a["score"] * 0 + 0.9
        annos.append(a)
    frames = detection_frames(waymo_root, ids, annos)
    for fid, fr in zip(ids, frames):
        side = read_sidecar(waymo_root, fid)
        assert fr["gt_boxes"] == [o["box"] for o in side["objects"]]
        for p, g in zip(fr["pred_boxes"], fr["gt_boxes"]):
            assert max(abs(a - b) for a, b in zip(p[:6], g[:6])) < 0.011
    res = evaluate(frames)
    for name in ("Vehicle", "Pedestrian", "Cyclist"):
        key = "iou_0.7" if name == "Vehicle" else "iou_0.5"
        cell = res[name][key]["LEVEL_2"]["ALL"]
        present = any(name in f.get("gt_classes", []) for f in frames)
        assert cell["AP"] == (pytest.approx(1.0, abs=1e-6) if present else 0.0)


@pytest.mark.slow
def test_real_model_trains_on_converted_waymo(waymo_root, tmp_path):
    """A few steps of the real detector (the shrunk synthetic config) on the converted
    data, then its evaluation with the Waymo metrics."""
    from mononerd.config import load_config
    from mononerd.engine.trainer import train

    cfg = load_config("synthetic", **{
        "data.root": str(waymo_root), "data.synthetic": None, "data.cache": False,
        "data.classes": ["Car", "Pedestrian", "Cyclist"],
        "model.head.anchors": [  # the KITTI config's three classes
            {"class_name": "Car", "size": [3.9, 1.6, 1.56], "rotations": [0.0, 1.57],
             "bottom_height": -1.78, "matched_threshold": 0.6, "unmatched_threshold": 0.45},
            {"class_name": "Pedestrian", "size": [0.8, 0.6, 1.73], "rotations": [0.0, 1.57],
             "bottom_height": -0.6, "matched_threshold": 0.5, "unmatched_threshold": 0.35},
            {"class_name": "Cyclist", "size": [1.76, 0.6, 1.73], "rotations": [0.0, 1.57],
             "bottom_height": -0.6, "matched_threshold": 0.5, "unmatched_threshold": 0.35}],
        "train.batch_size": 1, "train.epochs": 1, "train.workers": 0, "train.eval_every": 0,
        "model.frustum.num_planes": 16})  # fmt: skip
    res = train(cfg, tmp_path / "run", max_steps=2, device="cpu", progress=False)
    assert res["step"] == 2
    waymo = res["eval"]["waymo"]
    assert set(waymo) == {"Vehicle", "Pedestrian", "Cyclist"}
    cell = waymo["Vehicle"]["iou_0.7"]["LEVEL_1"]["ALL"]
    assert 0.0 <= cell["APH"] <= cell["AP"] <= 1.0


def test_detection_frames_checks_the_unrounded_detections(waymo_root):
    from mononerd.data.kitti_format import read_label_file
    from mononerd.engine.waymo_eval import detection_frames

    ids = (waymo_root / "ImageSets" / "val.txt").read_text().split()[:1]
    anno = read_label_file(waymo_root / "training" / "label_2" / f"{ids[0]}.txt")
    anno["score"] = anno["score"] * 0 + 0.9
    with pytest.raises(ValueError, match="1 frames"):
        detection_frames(waymo_root, ids, [anno], exact=[])
    short = {k: anno[k][:-1] for k in ("location", "dimensions", "rotation_y", "score")}
    with pytest.raises(ValueError, match=f"frame {ids[0]}: .* unrounded detections"):
        detection_frames(waymo_root, ids, [anno], exact=[short])


class _SidecarDetector(torch.nn.Module):
    """Detects each frame's sidecar objects exactly: the vehicle boxes taken to the
    camera with the frame's ``Tr_velo_to_cam``, as float32 pseudo-LiDAR boxes."""

    def __init__(self, root, classes):
        from mononerd.data.kitti import frame_file
        from mononerd.data.kitti_format import read_calib
        from mononerd.data.waymo import WAYMO_NAMES, read_sidecar, vehicle_boxes_to_camera
        from mononerd.geometry import boxes_cam_to_lidar

        super().__init__()
        label = {WAYMO_NAMES[c]: k for k, c in enumerate(classes)}
        self.dets = {}
        for fid in (root / "ImageSets" / "val.txt").read_text().split():
            objs = read_sidecar(root, fid)["objects"]
            T = read_calib(frame_file(root, "val", "calib", fid)).velo_to_rect()
            cam = vehicle_boxes_to_camera(np.array([o["box"] for o in objs]), T)
            self.dets[fid] = {
                "boxes_lidar": torch.from_numpy(boxes_cam_to_lidar(cam).astype(np.float32)),
                "scores": torch.linspace(0.9, 0.5, len(objs)),
                "labels": torch.tensor([label[o["type"]] for o in objs])}

    def forward(self, batch):
        return {"detections": [self.dets[fid] for fid in batch["frame_id"]]}


def test_eval_scores_the_unrounded_boxes(waymo_root, tmp_path):
    """``mononerd eval``'s Waymo frames hold the model's boxes in the vehicle frame to
    float32 rounding, not the two decimals of the KITTI detection files (up to 5 mm and
    5 mrad off); boxes equal to the GT then score AP 1 at every threshold."""
    from mononerd.config import load_config
    from mononerd.data.kitti import frame_file
    from mononerd.data.kitti_format import read_calib
    from mononerd.data.waymo import camera_boxes_to_vehicle, read_sidecar
    from mononerd.engine.evaluate import evaluate_model
    from mononerd.geometry import boxes_lidar_to_cam

    cfg = load_config(write_config(tmp_path / "cfg.yaml", waymo_root, synthetic=False))
    model = _SidecarDetector(waymo_root, cfg.data.classes)
    res = evaluate_model(model, cfg, "val", tmp_path / "ev")
    with gzip.open(tmp_path / "ev" / "waymo_frames.json.gz", "rt") as f:
        frames = json.load(f)["frames"]
    n = 0
    for fr in frames:
        fid = fr["frame_id"]
        gt = np.array([o["box"] for o in read_sidecar(waymo_root, fid)["objects"]])
        pred = np.array(fr["pred_boxes"])
        assert pred.shape == gt.shape and fr["pred_classes"] == fr["gt_classes"]
        # the float32 model boxes, converted in float64: exactly these numbers
        det = model.dets[fid]
        T = read_calib(frame_file(waymo_root, "val", "calib", fid)).velo_to_rect()
        want = camera_boxes_to_vehicle(boxes_lidar_to_cam(det["boxes_lidar"].double().numpy()), T)
        np.testing.assert_array_equal(pred, want)
        np.testing.assert_array_equal(fr["pred_scores"], det["scores"].double().numpy())
        # and the GT to float32 rounding (the KITTI lines are up to 5e-3 off)
        np.testing.assert_allclose(pred[:, :6], gt[:, :6], rtol=0, atol=1e-4)
        # (the heading's round trip through a camera that is not level is not exact:
        # ry keeps only the length axis' direction in the camera's x-z plane, ~1e-4 here)
        dh = np.angle(np.exp(1j * (pred[:, 6] - gt[:, 6])))
        np.testing.assert_allclose(dh, 0.0, rtol=0, atol=3e-4)
        n += len(gt)
    assert n > 5
    waymo = res["waymo"]
    for name, cells in waymo.items():
        if any(name in fr.get("gt_classes", []) for fr in frames):
            for iou, table in cells.items():
                assert table["LEVEL_2"]["ALL"]["AP"] == pytest.approx(1.0, abs=1e-6), (name, iou)
                assert table["LEVEL_2"]["ALL"]["APH"] == pytest.approx(1.0, abs=1e-4), (name, iou)
