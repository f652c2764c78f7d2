"""Detections -> KITTI label lines (mononerd.data.kitti_output)."""

import numpy as np
import pytest
import torch

from mononerd.data.kitti_format import parse_label_lines
from mononerd.data.kitti_output import kitti_detections, kitti_lines
from mononerd.geometry import (
    Camera,
    boxes_cam_to_lidar,
    boxes_lidar_to_cam,
    boxes_to_2d,
    crop_projection,
    ry_to_alpha,
)

# KITTI-like P2 (frame 000000)
P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728],
               [0.0, 721.5377, 172.854, 0.2163791],
               [0.0, 0.0, 1.0, 0.002745884]])


def _cam_boxes():
    return np.array([[1.5, 1.6, 12.0, 1.5, 1.6, 3.9, 0.3],
                     [-4.0, 1.7, 25.0, 1.7, 0.6, 0.8, -1.2],
                     [3.0, 1.5, 8.0, 1.7, 0.6, 1.8, 2.9]])


def _parse(lines):
    return parse_label_lines(lines, require_score=True)


def _camera(P, image_shape=(375, 1242)):
    """An uncropped, unscaled camera of the original image (float64 P)."""
    return Camera(torch.tensor(P), crop=torch.tensor([0, 0]), scale=torch.tensor(1.0),
                  image_shape=torch.tensor(image_shape))


def test_kitti_lines_round_trip_uncropped():
    cam = _cam_boxes()
    lidar = boxes_cam_to_lidar(cam)
    scores, labels = np.array([0.9, 0.5, 0.25]), np.array([0, 1, 2])
    names = ("Car", "Pedestrian", "Cyclist")
    lines = kitti_lines(torch.tensor(lidar, dtype=torch.float32), torch.tensor(scores),
                        torch.tensor(labels), names, _camera(P2))
    anno = _parse(lines)
    assert list(anno["name"]) == list(names)
    np.testing.assert_allclose(anno["location"], cam[:, :3], atol=0.006)
    np.testing.assert_allclose(anno["dimensions"], cam[:, 3:6], atol=0.006)
    np.testing.assert_allclose(anno["rotation_y"], cam[:, 6], atol=0.006)
    np.testing.assert_allclose(anno["alpha"], ry_to_alpha(cam[:, 6], cam[:, 0], cam[:, 2]),
                               atol=0.006)
    box2d, ok = boxes_to_2d(P2, cam, (375, 1242))
    assert ok.all()
    np.testing.assert_allclose(anno["bbox"], box2d, atol=0.006)
    np.testing.assert_allclose(anno["score"], scores, atol=1e-4)
    assert (anno["truncated"] == -1).all() and (anno["occluded"] == -1).all()


def test_kitti_lines_undo_crop_and_scale():
    cam = _cam_boxes()
    lidar = boxes_cam_to_lidar(cam)
    args = (np.ones(3), np.zeros(3), ("Car",))
    ref = _parse(kitti_lines(lidar, *args, _camera(P2)))
    top, left, scale = 55, 31, 0.5
    P2c = crop_projection(P2, top, left, scale)
    got = _parse(kitti_lines(lidar, *args, Camera(torch.tensor(P2c, dtype=torch.float32),
                                                  crop=torch.tensor([top, left]),
                                                  scale=torch.tensor(scale),
                                                  image_shape=torch.tensor([375, 1242]))))
    np.testing.assert_allclose(got["bbox"], ref["bbox"], atol=0.02)
    np.testing.assert_allclose(got["location"], ref["location"], atol=1e-9)


def test_kitti_lines_drops_invisible_and_clips_partial():
    cam = np.array([[0.0, 1.6, -10.0, 1.5, 1.6, 3.9, 0.0],     # behind the camera
                    [-60.0, 1.6, 5.0, 1.5, 1.6, 3.9, 0.0],     # far left, outside the image
                    [2.0, 1.6, 0.5, 1.5, 1.6, 3.9, 0.0],       # partly behind the camera
                    [1.0, 1.6, 10.0, 1.5, 1.6, 3.9, 0.0]])     # visible
    lines = kitti_lines(boxes_cam_to_lidar(cam), np.ones(4), np.zeros(4), ("Car",),
                        _camera(P2))
    anno = _parse(lines)
    assert len(lines) == 2
    np.testing.assert_allclose(anno["location"], cam[2:, :3], atol=0.006)
    x1, y1, x2, y2 = anno["bbox"][0]
    assert x2 == pytest.approx(1241) and y2 == pytest.approx(374) and x1 < x2 and y1 < y2


def test_kitti_lines_of_no_detections():
    assert kitti_lines(np.zeros((0, 7)), [], [], ("Car",), _camera(P2)) == []


@pytest.mark.parametrize("label", [1, -1])
def test_kitti_lines_refuse_a_label_outside_the_classes(label):
    box = np.array([[10.0, 0.0, -1.0, 3.9, 1.6, 1.5, 0.0]])
    with pytest.raises(ValueError, match=rf"0-based indices into class_names .*got {label}"):
        kitti_lines(box, [0.9], [label], ("Car",), _camera(P2))


def test_kitti_detections_are_the_lines_unrounded():
    """The unrounded values are the kept boxes' float64 camera boxes (row for row with
    the lines; the dropped boxes left out), and the lines round them."""
    cam = np.array([[0.0, 1.6, -10.0, 1.5, 1.6, 3.9, 0.0],         # behind the camera
                    [2.0, 1.6, 0.5, 1.5, 1.6, 3.9, 0.0],           # partly behind
                    [-60.0, 1.6, 5.0, 1.5, 1.6, 3.9, 0.0],         # outside the image
                    [1.2345, 1.6789, 10.4321, 0.987, 0.6543, 0.8123, 0.3333]])
    lidar = torch.tensor(boxes_cam_to_lidar(cam), dtype=torch.float32)
    scores = torch.tensor([0.1, 0.23456, 0.3, 0.87654])
    lines, exact = kitti_detections(lidar, scores, np.zeros(4), ("Car",), _camera(P2))
    assert lines == kitti_lines(lidar, scores, np.zeros(4), ("Car",), _camera(P2))
    assert len(lines) == 2
    want = boxes_lidar_to_cam(lidar.double().numpy())[[1, 3]]
    np.testing.assert_array_equal(exact["location"], want[:, :3])
    np.testing.assert_array_equal(exact["dimensions"], want[:, 3:6])
    np.testing.assert_array_equal(exact["rotation_y"], want[:, 6])
    np.testing.assert_array_equal(exact["score"], scores.double().numpy()[[1, 3]])
    assert exact["location"].dtype == np.float64
    anno = _parse(lines)
    for k in ("location", "dimensions", "rotation_y"):
        np.testing.assert_array_equal(anno[k], np.round(exact[k], 2) + 0.0)
        assert np.abs(anno[k] - exact[k]).max() > 1e-3  # the lines are rounded, these not
    np.testing.assert_array_equal(anno["score"], np.round(exact["score"], 4))
    empty = kitti_detections(np.zeros((0, 7)), [], [], ("Car",), _camera(P2))[1]
    assert all(v.shape[0] == 0 for v in empty.values())
