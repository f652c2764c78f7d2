"""The synthetic scenes as a small Waymo Open Dataset v1 segment (tests of the converter).

:func:`write_segment` renders frames with :func:`mononerd.data.synthetic.render_frame`
(the same scenes, images, LiDAR and labels as ``make_synthetic`` writes for the same
seed and config) and writes them as ``dataset_pb2.Frame`` protos into a TFRecord file
with the official package (TensorFlow; imported when called):

- *Vehicle frame*: the generator's Velodyne frame turned about z by half a LiDAR
  column, ``X_vehicle = Rz(pi / n) X_velo`` (``n = lidar_azimuths``): Waymo's range
  image has its column azimuths at ``pi - (2 j + 1) pi / n`` in the vehicle frame
  (``range_image_utils.compute_range_image_polar``), and the generator casts its rays
  at ``-pi + 2 pi k / n`` in the Velodyne frame; the turn puts ray k on column
  ``n - 1 - k``. The frame pose (vehicle -> world) moves 1 m forward per frame.
- *FRONT camera*: the JPEG of ``image_2`` (quality 95); intrinsic ``[f_u, f_v, c_u,
  c_v, 0, 0, 0, 0, 0]`` from P2 (no distortion); extrinsic = camera (Waymo axes) ->
  vehicle, the inverse of ``P2``'s camera pose ``[I | K^-1 p_4] R0_rect Tr_velo_to_cam
  Rz(pi / n)^-1`` with the axes changed, so that projecting a vehicle point through it
  gives the generator's pixel.
- *TOP LiDAR*: one range image ``[64, n, 4]`` (range, the generator's reflectance as
  intensity, elongation 0, ``is_in_nlz = -1``; -1 range where no return), beam
  inclinations = the generator's 64 elevations (ascending, as Waymo stores them),
  extrinsic ``Rz(pi / n)``, per-pixel poses = the frame pose, camera projections of the
  returns into FRONT (``[1, col, row, 0, 0, 0]``, zeros outside the image).
- *Laser labels*: every placed object (also those the camera does not see): Car and Van
  as TYPE_VEHICLE, Pedestrian, Cyclist; the camera box with its centre moved to the
  vehicle frame and its length axis projected to a heading
  (:func:`mononerd.data.waymo.camera_boxes_to_vehicle`); ``num_lidar_points_in_box``
  counted from the frame's points in that (vehicle-upright) box.

``frames_without_front=True`` leaves the FRONT camera out (a bad-input test).
"""

from __future__ import annotations

import io
import os
import zlib
from dataclasses import replace
from pathlib import Path
from typing import Optional

import numpy as np

from mononerd.data.synthetic import _BEAMS, SyntheticConfig, SyntheticFrame, render_frame
from mononerd.data.waymo import FRONT, camera_boxes_to_vehicle, require_waymo

__all__ = ["vehicle_from_velo", "write_segment"]

_TYPES = {"Car": 1, "Van": 1, "Pedestrian": 2, "Cyclist": 4}
_B = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # Waymo cam from KITTI


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def vehicle_from_velo(config: SyntheticConfig) -> np.ndarray:
    """4x4 ``X_vehicle = T X_velo`` of the segment: a turn of half a LiDAR column."""
    return _rz(np.pi / config.lidar_azimuths)


def _camera_from_vehicle_kitti(fr: SyntheticFrame, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K 3x3, 4x4 camera-2 (KITTI axes) from vehicle) of a rendered frame."""
    P2 = fr.calib.P2
    K = P2[:, :3]
    t2 = np.linalg.solve(K, P2[:, 3])
    C = np.eye(4)
    C[:3, 3] = t2
    return K, C @ fr.calib.velo_to_rect() @ np.linalg.inv(V)


def _matrix(cls, array: np.ndarray) -> bytes:
    """A zlib-compressed ``MatrixFloat`` / ``MatrixInt32`` of ``array`` (its shape kept)."""
    m = cls()
    m.shape.dims.extend(array.shape)
    m.data.extend(array.ravel().tolist())
    return zlib.compress(m.SerializeToString())


def _points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Points ``[N, 3]`` inside each vehicle box ``[M, 7]`` (upright, centre): counts [M]."""
    out = np.zeros(len(boxes), dtype=np.int64)
    for i, (x, y, z, l, w, h, t) in enumerate(boxes):
        d = points[:, :3] - np.array([x, y, z])
        c, s = np.cos(t), np.sin(t)
        a, b = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        out[i] = int(np.sum((np.abs(a) <= l / 2) & (np.abs(b) <= w / 2)
                            & (np.abs(d[:, 2]) <= h / 2)))
    return out


def _range_image(points_velo: np.ndarray, n_az: int) -> tuple[np.ndarray, np.ndarray]:
    """``([64, n, 4] range image, [N, 2] (row, col) of each point)`` from the
    generator's Velodyne points (one return per ray)."""
    xyz = points_velo[:, :3].astype(np.float64)
    r = np.linalg.norm(xyz, axis=1)
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    k = np.rint((az + np.pi) / (2 * np.pi) * n_az).astype(np.int64) % n_az
    col = (n_az - 1 - k) % n_az
    el = np.rad2deg(np.arcsin(np.clip(xyz[:, 2] / np.maximum(r, 1e-9), -1, 1)))
    row = np.argmin(np.abs(el[:, None] - _BEAMS[None, :]), axis=1)
    flat = row * n_az + col
    if np.unique(flat).size != flat.size:
        raise RuntimeError("two synthetic LiDAR points fall on one range-image pixel: the "
                           "generator's scan no longer has one return per ray")
    ri = np.zeros((len(_BEAMS), n_az, 4), dtype=np.float32)
    ri[..., 0] = -1.0
    ri[..., 3] = -1.0
    ri[row, col, 0] = r
    ri[row, col, 1] = points_velo[:, 3]
    return ri, np.stack([row, col], 1)


def _frame_proto(fr: SyntheticFrame, index: int, name: str, config: SyntheticConfig,
                 with_front: bool, dataset_pb2, label_pb2):
    from PIL import Image

    n_az = config.lidar_azimuths
    V = vehicle_from_velo(config)
    K, T_kcam = _camera_from_vehicle_kitti(fr, V)
    H, W = fr.image_2.shape[:2]
    frame = dataset_pb2.Frame()
    frame.context.name = name
    frame.timestamp_micros = 1_500_000_000_000_000 + 100_000 * index
    pose = np.eye(4)
    pose[0, 3] = float(index)  # 1 m forward per frame
    frame.pose.transform.extend(pose.ravel().tolist())

    if with_front:
        cam = frame.context.camera_calibrations.add()
        cam.name = FRONT
        cam.intrinsic.extend([K[0, 0], K[1, 1], K[0, 2], K[1, 2], 0.0, 0.0, 0.0, 0.0, 0.0])
        T_wcam = np.eye(4)
        T_wcam[:3] = _B @ T_kcam[:3]
        cam.extrinsic.transform.extend(np.linalg.inv(T_wcam).ravel().tolist())
        cam.width, cam.height = W, H
        buf = io.BytesIO()
        Image.fromarray(fr.image_2).save(buf, format="JPEG", quality=95)
        img = frame.images.add()
        img.name = FRONT
        img.image = buf.getvalue()
        img.pose.transform.extend(pose.ravel().tolist())

    laser_cal = frame.context.laser_calibrations.add()
    laser_cal.name = dataset_pb2.LaserName.TOP
    incl = np.deg2rad(_BEAMS[::-1])  # ascending
    laser_cal.beam_inclinations.extend(incl.tolist())
    laser_cal.beam_inclination_min, laser_cal.beam_inclination_max = incl[0], incl[-1]
    laser_cal.extrinsic.transform.extend(V.ravel().tolist())

    ri, rc = _range_image(fr.points, n_az)
    pts_v = fr.points[:, :3].astype(np.float64) @ V[:3, :3].T
    cp = np.zeros((len(_BEAMS), n_az, 6), dtype=np.int32)
    if with_front:
        c = pts_v @ T_kcam[:3, :3].T + T_kcam[:3, 3]
        uvw = c @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
            ok = (uvw[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        cp[rc[ok, 0], rc[ok, 1], 0] = FRONT
        cp[rc[ok, 0], rc[ok, 1], 1] = u[ok].astype(np.int32)
        cp[rc[ok, 0], rc[ok, 1], 2] = v[ok].astype(np.int32)
    pix_pose = np.zeros((len(_BEAMS), n_az, 6), dtype=np.float32)
    pix_pose[..., 3:] = pose[:3, 3]  # roll, pitch, yaw 0; the frame's translation
    laser = frame.lasers.add()
    laser.name = dataset_pb2.LaserName.TOP
    laser.ri_return1.range_image_compressed = _matrix(dataset_pb2.MatrixFloat, ri)
    laser.ri_return1.camera_projection_compressed = _matrix(dataset_pb2.MatrixInt32, cp)
    laser.ri_return1.range_image_pose_compressed = _matrix(dataset_pb2.MatrixFloat,
                                                           pix_pose)

    T_rect_from_veh = fr.calib.velo_to_rect() @ np.linalg.inv(V)
    boxes_v = camera_boxes_to_vehicle(fr.boxes, T_rect_from_veh)
    counts = _points_in_boxes(pts_v, boxes_v)
    for k, (nm, b) in enumerate(zip(fr.names, boxes_v)):
        lb = frame.laser_labels.add()
        lb.box.center_x, lb.box.center_y, lb.box.center_z = b[:3]
        lb.box.length, lb.box.width, lb.box.height, lb.box.heading = b[3:]
        lb.type = _TYPES[nm]
        lb.id = f"{name}-{index}-{k}"
        lb.num_lidar_points_in_box = int(counts[k])
        lb.detection_difficulty_level = 0  # unset: the metric derives it from the points
    return frame


def write_segment(path: str | os.PathLike, frames: int, seed: int = 0,
                  config: Optional[SyntheticConfig] = None, start: int = 0,
                  name: Optional[str] = None, frames_without_front: bool = False,
                  **overrides) -> list[SyntheticFrame]:
    """Write synthetic frames ``start .. start + frames - 1`` of ``seed`` as one Waymo
    segment (TFRecord of Frame protos) at ``path``; returns the rendered frames.
    ``config`` / ``overrides`` as :func:`mononerd.data.synthetic.make_synthetic`;
    ``name``: the context name (default ``synthetic_seed<seed>_<start>``)."""
    tf, dataset_pb2, _ = require_waymo()
    from waymo_open_dataset import label_pb2

    cfg = replace(config or SyntheticConfig(), **overrides)
    name = name or f"synthetic_seed{seed}_{start}"
    path = Path(path)
    rendered = []
    with tf.io.TFRecordWriter(str(path)) as writer:
        for i in range(start, start + frames):
            fr = render_frame(i, seed, cfg)
            proto = _frame_proto(fr, i - start, name, cfg, not frames_without_front,
                                 dataset_pb2, label_pb2)
            writer.write(proto.SerializeToString())
            rendered.append(fr)
    return rendered
