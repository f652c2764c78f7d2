"""Waymo Open Dataset v1 perception segments -> the KITTI layout (``mononerd convert-waymo``).

Reads ``segment-*.tfrecord`` files with the official ``waymo-open-dataset`` package
(TensorFlow; imported only when a segment is converted, see :func:`require_waymo`) and
writes what :class:`mononerd.data.kitti.KittiDataset` reads, one KITTI frame per sampled
Waymo frame::

    OUT/training/image_2/ID.png     the FRONT camera image (decoded JPEG, as PNG)
    OUT/training/calib/ID.txt       P2 = [K | 0], R0_rect = I, Tr_velo_to_cam
    OUT/training/velodyne/ID.bin    LiDAR points, vehicle frame, x y z intensity float32
    OUT/training/label_2/ID.txt     KITTI lines of the kept objects
    OUT/training/waymo/ID.json      sidecar: what the Waymo metric needs (below)
    OUT/segments/STEM.json          manifest of a finished segment (its frame ids)
    OUT/ImageSets/{train,val}.txt   the frames of the finished segments of each split

``ID`` is ``<context name>_<record index, 3 digits>`` (OpenPCDet's frame id).

Frames and geometry
-------------------
- The *camera frame* of the KITTI files is the FRONT camera in KITTI axes (x right,
  y down, z forward): ``X_cam = A inv(E) X_vehicle`` with ``E`` the camera's extrinsic
  (camera -> vehicle, Waymo camera axes x forward, y left, z up) and
  ``A = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]``. ``Tr_velo_to_cam`` is that 3x4 map,
  ``R0_rect`` the identity and ``P2 = [[f_u, 0, c_u, 0], [0, f_v, c_v, 0], [0, 0, 1, 0]]``
  from the intrinsic (lens distortion is not undone, as in the KITTI-format Waymo
  conversions), so ``P2 @ Tr_velo_to_cam`` takes vehicle-frame points to pixels.
- A vehicle-frame box ``(x, y, z, length, width, height, heading)`` (centre) becomes the
  KITTI box with the centre mapped exactly (the label's bottom centre is the camera
  centre plus ``h / 2`` along the camera y axis) and ``ry = atan2(-d_z, d_x)`` of the
  heading direction ``d = R (cos heading, sin heading, 0)`` in the camera
  (:func:`vehicle_boxes_to_camera`); :func:`camera_boxes_to_vehicle` is the inverse
  (exact for the centre; for the heading to second order in the camera's tilt).
- The points are the first returns of all LiDARs, the official range-image
  conversion (``frame_utils.convert_range_image_to_cartesian``: beam inclinations,
  extrinsics, the TOP LiDAR's per-pixel poses), without the points in no-label zones
  (OpenPCDet's ``NLZ_flag == -1``); intensity as Waymo gives it.

The paper's protocol (CaDDN's Waymo setting)
--------------------------------------------
- Camera: FRONT only, read at 640 x 960 (``configs/waymo.yaml``: ``scale: 0.5`` of the
  1280 x 1920 image). The images are written at full size.
- Objects kept (label lines and sidecar, one to one and in the same order): laser labels
  of type Vehicle, Pedestrian or Cyclist (Unknown and Sign are dropped: OpenPCDet's
  ``waymo_utils.generate_labels`` drops ``unknown`` and the evaluated classes are these
  three), with ``num_lidar_points_in_box > 0`` (the official evaluation drops the others,
  OpenPCDet's ``waymo_eval.py`` ``nonzero_mask``), whose box centre lies in front of the
  FRONT camera and projects inside its image: CaDDN keeps only the objects in the front
  camera's field of view, for training and evaluation (TRAILab/CaDDN issues #65 and #80:
  its Waymo runs used a KITTI-format copy with 2D labels projected from the 3D boxes,
  filtered to the front camera's FOV). Vehicle is written as ``Car`` (the KITTI class
  the configs train), Pedestrian and Cyclist as themselves; occlusion is written as 0
  (Waymo has none), truncation and the 2D box as for the synthetic data
  (:func:`mononerd.geometry.image_boxes_and_truncation`).
- Sampling: every ``N``-th record of each segment (``--every``; records 0, N, 2N, ...).
  Default 3 for ``train`` and 1 for ``val``. CaDDN released no Waymo camera config
  (its docs/GETTING_STARTED.md: "only provide a CaDDN configuration for the KITTI
  dataset"); the sampled training set of 51,564 frames (MonoNeRD's paper, after CaDDN)
  is about a third of the 158,081 frames of the 798 training segments (a third:
  52,694), while the LiDAR ``SAMPLED_INTERVAL: train: 5`` of CaDDN's
  ``tools/cfgs/dataset_configs/waymo_dataset.yaml`` (OpenPCDet's) would give 31,617.
  Validation: all frames of the 202 segments.

Sidecar (``training/waymo/ID.json``): ``{"frame_id", "segment" (context name), "file",
"record" (index in the file), "timestamp_micros", "split", "image_shape" [H, W],
"pose" (vehicle -> world 4x4), "objects": [{"type", "box" [x, y, z, l, w, h, heading]
(vehicle frame), "num_lidar_points_in_box", "difficulty" (detection_difficulty_level,
0 = from the points), "id"}]}``; ``objects[i]`` is label line ``i``.

Robustness: every file is written to a temporary name and renamed; the sidecar is
written last, so a frame without a sidecar is not complete and is converted again. A
frame with its sidecar is not converted again (resumable), and a segment with its
manifest is skipped without being read. A corrupt (CRC) or truncated record raises
:class:`WaymoConversionError` naming the file and the record index; so does a record
that is not a Frame, or a frame without the FRONT camera image or calibration.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import numpy as np

from mononerd.data.kitti_format import Calibration, anno_from_objects, write_calib
from mononerd.fileio import atomic_write, atomic_write_via
from mononerd.geometry import image_boxes_and_truncation, ry_to_alpha, wrap_angle

__all__ = [
    "KITTI_NAMES",
    "WAYMO_NAMES",
    "WaymoConversionError",
    "camera_boxes_to_vehicle",
    "camera_from_vehicle",
    "configure_parser",
    "convert_segments",
    "default_every",
    "frame_id",
    "is_waymo_root",
    "kept_objects",
    "projection_matrix",
    "read_sidecar",
    "require_waymo",
    "run_cli",
    "vehicle_boxes_to_camera",
]

#: Waymo label type (label_pb2.Label.Type) -> class name; 0 unknown and 3 sign are dropped.
WAYMO_TYPES = {1: "Vehicle", 2: "Pedestrian", 4: "Cyclist"}
#: Waymo class -> the KITTI name written in label_2 (and back).
KITTI_NAMES = {"Vehicle": "Car", "Pedestrian": "Pedestrian", "Cyclist": "Cyclist"}
WAYMO_NAMES = {"Car": "Vehicle", "Van": "Vehicle", "Pedestrian": "Pedestrian",
               "Person_sitting": "Pedestrian", "Cyclist": "Cyclist"}
FRONT = 1  # dataset_pb2.CameraName.FRONT
SPLITS = ("train", "val")
# KITTI camera axes (x right, y down, z forward) from Waymo camera axes (x fwd, y left, z up)
_A = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
_SIDECAR_DIR = "waymo"


class WaymoConversionError(ValueError):
    """A segment that cannot be converted (names the file and the record)."""


def require_waymo():
    """``(tensorflow, dataset_pb2, frame_utils)``; a clear ImportError when missing."""
    try:
        import tensorflow as tf
        from waymo_open_dataset import dataset_pb2
        from waymo_open_dataset.utils import frame_utils
    except ImportError as exc:
        raise ImportError(
            f"converting Waymo segments needs the official waymo-open-dataset package and "
            f"TensorFlow ({exc}); on Python 3.11, in a separate virtual environment with "
            f"torch: pip install waymo-open-dataset-tf-2-12-0==1.6.7 (the mononerd[waymo] "
            f"extra; TensorFlow 2.13, numpy 1.23.5), then pip install 'typing-extensions>=4.10'"
            f" (the README's 'Waymo Open Dataset' section has the steps)") from None
    return tf, dataset_pb2, frame_utils


# ---------------------------------------------------------------------------
# geometry
# ---------------------------------------------------------------------------
def camera_from_vehicle(extrinsic: np.ndarray) -> np.ndarray:
    """4x4 ``T`` with ``X_cam = T X_vehicle``: KITTI camera axes from the camera's Waymo
    extrinsic (camera -> vehicle, 4x4 or its 16 values row-major)."""
    E = np.asarray(extrinsic, dtype=np.float64).reshape(4, 4)
    T = np.eye(4)
    T[:3] = _A @ np.linalg.inv(E)[:3]
    return T


def projection_matrix(intrinsic: Sequence[float]) -> np.ndarray:
    """``P2 = [K | 0]`` (3x4) from Waymo's intrinsic ``[f_u, f_v, c_u, c_v, k1, k2, p1,
    p2, k3]`` (distortion ignored)."""
    fu, fv, cu, cv = (float(v) for v in list(intrinsic)[:4])
    return np.array([[fu, 0.0, cu, 0.0], [0.0, fv, cv, 0.0], [0.0, 0.0, 1.0, 0.0]])


def vehicle_boxes_to_camera(boxes: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Vehicle boxes ``[N, 7] (x, y, z, l, w, h, heading)`` (centre) -> KITTI camera boxes
    ``[N, 7] (x, y, z, h, w, l, ry)`` (bottom centre) with ``T`` = camera from vehicle."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    T = np.asarray(T, dtype=np.float64)
    centre = b[:, :3] @ T[:3, :3].T + T[:3, 3]
    d = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6]), np.zeros(len(b))], 1) @ T[:3, :3].T
    ry = wrap_angle(np.arctan2(-d[:, 2], d[:, 0]))
    l, w, h = b[:, 3], b[:, 4], b[:, 5]
    return np.stack([centre[:, 0], centre[:, 1] + 0.5 * h, centre[:, 2], h, w, l, ry], 1)


def camera_boxes_to_vehicle(boxes_cam: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`vehicle_boxes_to_camera`: camera boxes ``(x, y, z, h, w, l, ry)``
    -> vehicle boxes ``(x, y, z, l, w, h, heading)``; heading = the azimuth of the
    camera's length axis ``(cos ry, 0, -sin ry)`` in the vehicle frame."""
    b = np.asarray(boxes_cam, dtype=np.float64).reshape(-1, 7)
    Tinv = np.linalg.inv(np.asarray(T, dtype=np.float64))
    h, w, l, ry = b[:, 3], b[:, 4], b[:, 5], b[:, 6]
    centre_cam = np.stack([b[:, 0], b[:, 1] - 0.5 * h, b[:, 2]], 1)
    centre = centre_cam @ Tinv[:3, :3].T + Tinv[:3, 3]
    e = np.stack([np.cos(ry), np.zeros(len(b)), -np.sin(ry)], 1) @ Tinv[:3, :3].T
    heading = wrap_angle(np.arctan2(e[:, 1], e[:, 0]))
    return np.concatenate([centre, np.stack([l, w, h, heading], 1)], 1)


def kept_objects(types: np.ndarray, boxes: np.ndarray, num_points: np.ndarray,
                 T: np.ndarray, P2: np.ndarray, image_shape: tuple[int, int]) -> np.ndarray:
    """Mask of the objects the protocol keeps (module docstring): a known type
    (Vehicle / Pedestrian / Cyclist), at least one LiDAR point, the box centre in front
    of the camera (z > 0) and projecting inside the ``image_shape`` (H, W) image."""
    types = np.asarray(types).reshape(-1)
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    H, W = image_shape
    c = b[:, :3] @ T[:3, :3].T + T[:3, 3]
    h = c @ P2[:, :3].T + P2[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]
        inside = (c[:, 2] > 0) & (h[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    known = np.isin(types, list(WAYMO_TYPES))
    return known & (np.asarray(num_points).reshape(-1) > 0) & inside


# ---------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------
def frame_id(segment: str, record: int) -> str:
    return f"{segment}_{record:03d}"


def default_every(split: str) -> int:
    """The sampling interval of a split when ``--every`` is not given (3 train, 1 val)."""
    return 3 if split == "train" else 1


def is_waymo_root(root: str | os.PathLike) -> bool:
    """Whether ``root`` is a converted Waymo dataset (it has ``training/waymo/``)."""
    return (Path(root) / "training" / _SIDECAR_DIR).is_dir()


def read_sidecar(root: str | os.PathLike, fid: str) -> dict:
    """The sidecar of frame ``fid`` (``training/waymo/<fid>.json``)."""
    path = Path(root) / "training" / _SIDECAR_DIR / f"{fid}.json"
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise WaymoConversionError(f"{path}: missing (frame {fid!r} is not converted)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise WaymoConversionError(f"{path}: not a JSON sidecar ({exc})") from None


def _label_text(anno: dict) -> str:
    from mononerd.data.kitti_format import format_label_line

    lines = []
    for i in range(len(anno["name"])):
        lines.append(format_label_line(
            str(anno["name"][i]), float(anno["truncated"][i]), int(anno["occluded"][i]),
            float(anno["alpha"][i]), anno["bbox"][i], anno["dimensions"][i],
            anno["location"][i], float(anno["rotation_y"][i])))
    return "".join(line + "\n" for line in lines)


# ---------------------------------------------------------------------------
# one frame
# ---------------------------------------------------------------------------
def _where(path: Path, record: int) -> str:
    return f"{path}: record {record}"


def _range_images(frame, dataset_pb2) -> tuple[dict, Any]:
    """First-return range images ``{laser name: [MatrixFloat]}`` and the TOP LiDAR's
    per-pixel poses (what ``frame_utils.parse_range_image_and_camera_projection``
    returns; decompressed here with zlib, because that function hands a ``bytearray``
    to ``ParseFromString``, which protobuf's upb backend refuses)."""
    import zlib

    images, top_pose = {}, dataset_pb2.MatrixFloat()
    for laser in frame.lasers:
        ri = laser.ri_return1
        if not ri.range_image_compressed:
            continue
        m = dataset_pb2.MatrixFloat()
        m.ParseFromString(zlib.decompress(ri.range_image_compressed))
        images[laser.name] = [m]
        if laser.name == dataset_pb2.LaserName.TOP and ri.range_image_pose_compressed:
            top_pose.ParseFromString(zlib.decompress(ri.range_image_pose_compressed))
    return images, top_pose


def _lidar_points(frame, tf, dataset_pb2, frame_utils, where: str) -> np.ndarray:
    """First-return points of all LiDARs (vehicle frame), no-label-zone points dropped,
    as float32 ``[N, 4]`` (x, y, z, intensity)."""
    import zlib

    from google.protobuf.message import DecodeError

    try:
        range_images, top_pose = _range_images(frame, dataset_pb2)
        missing = [c.name for c in frame.context.laser_calibrations
                   if c.name not in range_images]
        if missing:
            raise KeyError(f"LiDARs {missing} are calibrated but have no range image")
        cartesian = frame_utils.convert_range_image_to_cartesian(
            frame, range_images, top_pose, ri_index=0, keep_polar_features=True)
    except (tf.errors.OpError, KeyError, ValueError, zlib.error, DecodeError) as exc:
        raise WaymoConversionError(f"{where}: cannot read the range images ({exc})") from None
    out = []
    for name in sorted(cartesian):
        ri = range_images[name][0]
        raw = np.asarray(ri.data, dtype=np.float32).reshape(tuple(ri.shape.dims))
        cart = np.asarray(cartesian[name])  # [H, W, 6]: range, intensity, elongation, x, y, z
        mask = (raw[..., 0] > 0) & (raw[..., 3] == -1)
        out.append(np.concatenate([cart[mask][:, 3:6], cart[mask][:, 1:2]], 1))
    if not out:
        return np.zeros((0, 4), np.float32)
    return np.ascontiguousarray(np.concatenate(out).astype(np.float32))


def _front(frame, where: str):
    cams = {c.name: c for c in frame.context.camera_calibrations}
    images = {im.name: im for im in frame.images}
    if FRONT not in cams or FRONT not in images:
        missing = "calibration" if FRONT not in cams else "image"
        have = sorted(set(cams) | set(images))
        raise WaymoConversionError(
            f"{where}: no FRONT camera {missing} (camera names present: {have or 'none'}); "
            f"the protocol uses the FRONT camera (dataset_pb2.CameraName.FRONT = 1)")
    return cams[FRONT], images[FRONT]


def convert_frame(frame, tf, dataset_pb2, frame_utils, where: str) -> dict[str, Any]:
    """One Waymo Frame -> ``{"image" uint8 [H, W, 3], "calib", "points", "anno",
    "objects"}`` (the objects of the sidecar, one per label line)."""
    from PIL import Image

    calib_pb, image_pb = _front(frame, where)
    try:
        with Image.open(io.BytesIO(image_pb.image)) as im:
            image = np.array(im.convert("RGB"))
    except (OSError, SyntaxError, ValueError) as exc:
        raise WaymoConversionError(f"{where}: cannot decode the FRONT image ({exc})") from None
    H, W = image.shape[:2]
    if (calib_pb.height, calib_pb.width) not in ((H, W), (0, 0)):
        raise WaymoConversionError(
            f"{where}: FRONT image is {H}x{W} but its calibration says "
            f"{calib_pb.height}x{calib_pb.width}")
    if len(calib_pb.intrinsic) < 4 or len(calib_pb.extrinsic.transform) != 16:
        raise WaymoConversionError(f"{where}: FRONT calibration without intrinsic/extrinsic")
    T = camera_from_vehicle(calib_pb.extrinsic.transform)
    P2 = projection_matrix(calib_pb.intrinsic)
    calib = Calibration(P2, np.eye(3), T[:3].copy())
    points = _lidar_points(frame, tf, dataset_pb2, frame_utils, where)

    labels = list(frame.laser_labels)
    types = np.array([lb.type for lb in labels], dtype=np.int64)
    boxes = np.array([[lb.box.center_x, lb.box.center_y, lb.box.center_z, lb.box.length,
                       lb.box.width, lb.box.height, lb.box.heading] for lb in labels],
                     dtype=np.float64).reshape(-1, 7)
    npts = np.array([lb.num_lidar_points_in_box for lb in labels], dtype=np.int64)
    keep = kept_objects(types, boxes, npts, T, P2, (H, W))
    idx = np.flatnonzero(keep)
    cam = vehicle_boxes_to_camera(boxes[idx], T)
    box2d, trunc, _ = image_boxes_and_truncation(P2, cam, (H, W))
    objects, sidecar = [], []
    for j, k in enumerate(idx):
        name = WAYMO_TYPES[int(types[k])]
        x, y, z, h, w, l, ry = cam[j]
        objects.append(dict(name=KITTI_NAMES[name], truncated=float(trunc[j]), occluded=0,
                            alpha=float(ry_to_alpha(ry, x, z)), bbox=box2d[j],
                            dimensions=[h, w, l], location=[x, y, z], rotation_y=float(ry)))
        lb = labels[k]
        sidecar.append({"type": name, "box": boxes[k].tolist(),
                        "num_lidar_points_in_box": int(npts[k]),
                        "difficulty": int(lb.detection_difficulty_level), "id": str(lb.id)})
    return {"image": image, "calib": calib, "points": points,
            "anno": anno_from_objects(objects), "objects": sidecar,
            "pose": np.asarray(frame.pose.transform, dtype=np.float64).reshape(4, 4)
            if len(frame.pose.transform) == 16 else np.eye(4)}


def _write_frame(base: Path, fid: str, data: dict, meta: dict) -> None:
    from mononerd.data.synthetic import _save_png

    atomic_write_via(base / "image_2" / f"{fid}.png", lambda p: _save_png(p, data["image"], 1))
    atomic_write_via(base / "calib" / f"{fid}.txt", lambda p: write_calib(p, data["calib"]))
    atomic_write(base / "velodyne" / f"{fid}.bin", data["points"].tobytes(), fsync=False)
    atomic_write(base / "label_2" / f"{fid}.txt", _label_text(data["anno"]), fsync=False)
    side = dict(meta, image_shape=list(data["image"].shape[:2]), pose=data["pose"].tolist(),
                objects=data["objects"])
    atomic_write(base / _SIDECAR_DIR / f"{fid}.json", json.dumps(side) + "\n", fsync=False)


# ---------------------------------------------------------------------------
# segments
# ---------------------------------------------------------------------------
def _records(path: Path, tf, start_where):
    """(index, bytes) of the records of a TFRecord file; corrupt or truncated records
    raise :class:`WaymoConversionError` naming the file and the index."""
    index = 0
    try:
        for rec in tf.data.TFRecordDataset(str(path), compression_type=""):
            yield index, rec.numpy()
            index += 1
    except tf.errors.DataLossError as exc:
        import re

        m = re.search(r"(corrupted|truncated) record at (\d+)", str(exc))
        if m is None:
            detail = f"unreadable record ({str(exc).splitlines()[0] if str(exc) else exc!r})"
        elif m.group(1) == "corrupted":
            detail = f"corrupt record (CRC check failed) at byte {m.group(2)}"
        else:
            detail = f"truncated record at byte {m.group(2)} (the file ends inside it)"
        raise WaymoConversionError(f"{start_where(index)}: {detail}") from None


def _manifest_path(out: Path, path: Path) -> Path:
    return out / "segments" / f"{path.stem}.json"


def _write_split(out: Path, split: str) -> list[str]:
    ids: list[str] = []
    for m in sorted((out / "segments").glob("*.json")):
        data = json.loads(m.read_text(encoding="utf-8"))
        if data.get("split") == split:
            ids.extend(data["frames"])
    ids = sorted(set(ids))
    atomic_write(out / "ImageSets" / f"{split}.txt", "".join(i + "\n" for i in ids),
                 fsync=False)  # fmt: skip
    return ids


def convert_segments(paths: Iterable[str | os.PathLike], out: str | os.PathLike, split: str,
                     every: Optional[int] = None, progress: bool = True) -> dict[str, Any]:
    """Convert Waymo segments into ``out`` (the module docstring's layout and rules).

    ``split``: ``"train"`` or ``"val"`` (the ImageSets file the frames go to);
    ``every``: keep records 0, N, 2N, ... of each segment (default
    :func:`default_every`). Returns ``{"converted", "skipped", "segments", "frames"
    (ids of the split), "root"}``: frames converted now, frames or segments already done.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    every = default_every(split) if every is None else int(every)
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    paths = [Path(p) for p in paths]
    if not paths:
        raise ValueError("no segment files given")
    for p in paths:
        if not p.is_file():
            raise WaymoConversionError(f"{p}: no such segment file")
    tf, dataset_pb2, frame_utils = require_waymo()
    from google.protobuf.message import DecodeError
    from tqdm import tqdm

    out = Path(out)
    base = out / "training"
    for sub in ("image_2", "calib", "velodyne", "label_2", _SIDECAR_DIR):
        (base / sub).mkdir(parents=True, exist_ok=True)
    (out / "ImageSets").mkdir(parents=True, exist_ok=True)
    (out / "segments").mkdir(parents=True, exist_ok=True)
    converted = skipped = 0
    bar = tqdm(desc=f"convert-waymo {split}", unit="frame", disable=not progress)
    try:
        for path in paths:
            manifest = _manifest_path(out, path)
            if manifest.is_file():
                done = json.loads(manifest.read_text(encoding="utf-8"))
                if done.get("split") != split:
                    raise WaymoConversionError(
                        f"{path}: already converted into {out} as split {done.get('split')!r}"
                        f" ({manifest}); remove its frames and manifest to convert it as "
                        f"{split!r}")
                if done.get("every") == every:
                    skipped += len(done["frames"])
                    bar.update(len(done["frames"]))
                    continue
            segment, ids = None, []
            for index, raw in _records(path, tf, lambda i, p=path: _where(p, i)):
                if index % every:
                    continue
                where = _where(path, index)
                if segment is not None:
                    fid = frame_id(segment, index)
                    side = base / _SIDECAR_DIR / f"{fid}.json"
                    if side.is_file() and _sidecar_split(side, where, split):
                        ids.append(fid)
                        skipped += 1
                        bar.update()
                        continue
                frame = dataset_pb2.Frame()
                try:
                    frame.ParseFromString(raw)
                except DecodeError as exc:
                    raise WaymoConversionError(
                        f"{where}: not a Waymo Frame proto ({exc})") from None
                if segment is None:
                    segment = frame.context.name or path.stem
                fid = frame_id(segment, index)
                side = base / _SIDECAR_DIR / f"{fid}.json"
                if side.is_file() and _sidecar_split(side, where, split):
                    skipped += 1
                else:
                    data = convert_frame(frame, tf, dataset_pb2, frame_utils, where)
                    meta = {"frame_id": fid, "segment": segment, "file": path.name,
                            "record": index, "timestamp_micros": int(frame.timestamp_micros),
                            "split": split}
                    _write_frame(base, fid, data, meta)
                    converted += 1
                ids.append(fid)
                bar.update()
            atomic_write(manifest, (json.dumps({"segment": segment, "file": path.name,
                                                 "split": split, "every": every,
                                                 "frames": ids}) + "\n").encode(), fsync=False)
    finally:
        bar.close()
    frames = _write_split(out, split)
    return {"converted": converted, "skipped": skipped, "segments": len(paths),
            "frames": frames, "root": str(out)}


def _sidecar_split(side: Path, where: str, split: str) -> bool:
    """True when the converted frame belongs to ``split`` (an error otherwise)."""
    try:
        have = json.loads(side.read_text(encoding="utf-8")).get("split")
    except (json.JSONDecodeError, UnicodeDecodeError):
        return False  # unreadable: converted again
    if have != split:
        raise WaymoConversionError(
            f"{where}: frame {side.stem} was converted as split {have!r}, not {split!r}")
    return True


# ---------------------------------------------------------------------------
# command line: mononerd convert-waymo
# ---------------------------------------------------------------------------
def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("segments", nargs="+", metavar="SEGMENT.tfrecord",
                        help="Waymo Open Dataset v1 perception segments")
    parser.add_argument("--out", required=True, help="output folder (KITTI layout)")
    parser.add_argument("--split", required=True, choices=SPLITS,
                        help="ImageSets file the frames go to")
    parser.add_argument("--every", type=int, default=None, metavar="N",
                        help="keep every N-th frame of a segment (default: 3 for train, "
                             "1 for val)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run_cli(args: argparse.Namespace) -> int:
    try:
        info = convert_segments(args.segments, args.out, args.split, args.every,
                                progress=not args.quiet)
    except (WaymoConversionError, ValueError, ImportError, OSError) as exc:
        print(f"mononerd convert-waymo: error: {exc}", file=sys.stderr)
        return 1
    print(f"{info['converted']} frames converted, {info['skipped']} already there; "
          f"{len(info['frames'])} frames in {Path(info['root']) / 'ImageSets' / args.split}.txt")
    return 0
