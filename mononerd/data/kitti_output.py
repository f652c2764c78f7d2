"""Detections -> KITTI ``label_2`` lines in the original image's camera (the format
writer of ``eval`` and ``infer``; NumPy only, so it runs without torch).

:func:`kitti_lines` drops boxes that are entirely behind the camera or outside the
image, and bounds partly visible boxes by clipping the box at a near plane (the authors
sample a 7^3 grid on the box and keep the points in front of the camera).
:func:`kitti_detections` also returns the values the lines round, unrounded (the Waymo
evaluation, :mod:`mononerd.engine.waymo_eval`, scores those).
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from mononerd.data.kitti_format import format_label_line
from mononerd.geometry import (
    Camera,
    box_corners_cam,
    boxes_lidar_to_cam,
    boxes_to_2d,
    ry_to_alpha,
)

__all__ = ["BOX_EDGES", "NEAR_PLANE", "kitti_detections", "kitti_lines"]

# near plane (metres along the camera axis) at which boxes are cut for their 2D box
NEAR_PLANE = 0.01
# the 12 edges of a box (corner indices of mononerd.geometry.box_corners_cam)
BOX_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                      [0, 4], [1, 5], [2, 6], [3, 7]])


def _clipped_box_2d(P: np.ndarray, corners: np.ndarray, near: float) -> Optional[np.ndarray]:
    """Unclipped 2D box of the part of one box (``corners [8, 3]``, camera-rect) with
    homogeneous depth ``(P X)_3 >= near``; None if there is no such part."""
    X = np.concatenate([corners, np.ones((8, 1))], axis=1)
    w = X @ P[2]
    front = w >= near
    if not front.any():
        return None
    pts = [corners[front]]
    a, b = BOX_EDGES[:, 0], BOX_EDGES[:, 1]
    cross = front[a] != front[b]
    if cross.any():
        wa, wb = w[a[cross]], w[b[cross]]
        t = (near - wa) / (wb - wa)
        pts.append(corners[a[cross]] + t[:, None] * (corners[b[cross]] - corners[a[cross]]))
    pts = np.concatenate(pts)
    h = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ P.T
    uv = h[:, :2] / h[:, 2:3]
    return np.concatenate([uv.min(0), uv.max(0)])


def _np64(x) -> np.ndarray:
    """A tensor (any device) or array-like as a float64 array."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def kitti_lines(boxes_lidar, scores, labels, class_names: Sequence[str],
                camera: Camera) -> list[str]:
    """Detections of one frame -> KITTI ``label_2`` lines (with the score column).

    Args:
        boxes_lidar ``[N, 7]``, scores ``[N]``, labels ``[N]`` (0-based into
            ``class_names``): a detector's per-frame output
            (:meth:`mononerd.models.head.AnchorHead.detect`; tensors or arrays).
        camera: the frame's :class:`mononerd.geometry.Camera` (``batch["camera"][b]``):
            the network input's P2, the crop and scale, the original image's (H, W).

    The camera box (bottom centre, h w l, ry) comes from
    :func:`mononerd.geometry.boxes_lidar_to_cam`, alpha from
    :func:`mononerd.geometry.ry_to_alpha`. The 2D box encloses the projected 3D corners
    in the **original** image: P2 with the crop and scale undone
    (:meth:`mononerd.geometry.Camera.original_projection`), clipped to
    ``[0, W-1] x [0, H-1]`` (:func:`mononerd.geometry.boxes_to_2d`). A box partly
    behind the camera is first cut at the plane ``(P X)_3 = 0.01``. Boxes entirely
    behind that plane, or whose 2D box is empty after clipping (entirely outside the
    image), are dropped. Truncation and occlusion are written as -1.
    """
    return kitti_detections(boxes_lidar, scores, labels, class_names, camera)[0]


def kitti_detections(boxes_lidar, scores, labels, class_names: Sequence[str],
                     camera: Camera) -> tuple[list[str], dict[str, np.ndarray]]:
    """:func:`kitti_lines` and the same detections unrounded: ``(lines, exact)``.

    ``exact`` holds, for the M detections that have a line (in the lines' order), the
    values the lines round to two decimals (four for the score), in float64 and in the
    annotation layout of :mod:`mononerd.data.kitti_format`: ``location [M, 3]`` (bottom
    centre, camera-rect), ``dimensions [M, 3]`` (h, w, l), ``rotation_y [M]``,
    ``score [M]``; the camera box is :func:`mononerd.geometry.boxes_lidar_to_cam` of
    the float64 ``boxes_lidar``.
    """
    boxes = _np64(boxes_lidar).reshape(-1, 7)
    scores = _np64(scores).reshape(-1)
    labels = _np64(labels).reshape(-1).astype(np.int64)
    if labels.size and (labels.min() < 0 or labels.max() >= len(class_names)):
        bad = int(labels[(labels < 0) | (labels >= len(class_names))][0])
        raise ValueError(f"labels must be 0-based indices into class_names "
                         f"({len(class_names)} classes: {list(class_names)}), got {bad}")
    H, W = camera.original_image_shape()
    P = camera.original_projection()

    cam = boxes_lidar_to_cam(boxes)
    box2d, ok = boxes_to_2d(P, cam, (H, W))
    corners = box_corners_cam(cam)
    lines, kept = [], []
    for i in range(len(cam)):
        bb = box2d[i]
        w = np.concatenate([corners[i], np.ones((8, 1))], axis=1) @ P[2]
        if not np.all(w >= NEAR_PLANE):  # partly (or entirely) behind the camera
            raw = _clipped_box_2d(P, corners[i], NEAR_PLANE)
            if raw is None:
                continue
            bb = np.array([np.clip(raw[0], 0, W - 1), np.clip(raw[1], 0, H - 1),
                           np.clip(raw[2], 0, W - 1), np.clip(raw[3], 0, H - 1)])
            if not (bb[2] > bb[0] and bb[3] > bb[1]):
                continue
        elif not ok[i]:
            continue
        x, y, z, h, wd, ln, ry = cam[i]
        alpha = float(ry_to_alpha(ry, x, z))
        lines.append(format_label_line(
            class_names[labels[i]], -1.0, -1, alpha, bb, (h, wd, ln), (x, y, z), float(ry),
            float(scores[i])))
        kept.append(i)
    keep = np.asarray(kept, dtype=np.int64)
    exact = {"location": cam[keep, 0:3], "dimensions": cam[keep, 3:6],
             "rotation_y": cam[keep, 6], "score": scores[keep]}
    return lines, exact
