"""The Waymo metrics of an evaluation on a converted Waymo split (``mononerd eval``).

When ``data.root`` is a folder written by ``mononerd convert-waymo``
(:func:`mononerd.data.waymo.is_waymo_root`), :func:`waymo_result` turns the
detections of :func:`mononerd.engine.evaluate.evaluate_model` (the parsed KITTI lines
of each frame, camera frame, two decimals as in the detection files) back into the
vehicle frame and scores them with :func:`mononerd.eval.waymo.evaluate` against the
frames' sidecars:

- a detection box ``(x, y, z, h, w, l, ry)`` becomes the vehicle box
  ``(x, y, z, length, width, height, heading)`` with the frame's
  ``Tr_velo_to_cam`` (:func:`mononerd.data.waymo.camera_boxes_to_vehicle`: centre
  exact, heading = the azimuth of the box's length axis); the class ``Car`` (``Van``)
  is ``Vehicle``, ``Pedestrian`` and ``Cyclist`` keep their names, other classes are
  dropped; the score is the detection file's;
- the ground truth is the sidecar's objects (the protocol's objects: FRONT camera
  field of view, at least one LiDAR point) with their ``num_lidar_points_in_box`` and
  ``difficulty``.

The frames (the layout of ``mononerd eval-waymo``'s input) are written to
``OUT/waymo_frames.json.gz`` next to ``metrics.json``, so ``mononerd eval-waymo
OUT/waymo_frames.json.gz`` gives the same table.
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

__all__ = ["detection_frames", "format_waymo", "waymo_result", "write_frames"]


def detection_frames(root: str | Path, ids: Sequence[str], dt_annos: Sequence[dict]) -> list:
    """Frames in the input layout of :func:`mononerd.eval.waymo.evaluate` for the frames
    ``ids`` of the converted dataset at ``root`` and their detections ``dt_annos``
    (KITTI annotations, :mod:`mononerd.data.kitti_format`, with scores)."""
    from mononerd.data.kitti_format import read_calib
    from mononerd.data.waymo import WAYMO_NAMES, camera_boxes_to_vehicle, read_sidecar

    root = Path(root)
    frames = []
    for fid, dt in zip(ids, dt_annos):
        side = read_sidecar(root, fid)
        calib = read_calib(root / "training" / "calib" / f"{fid}.txt")
        T = calib.velo_to_rect()
        objs = side.get("objects", [])
        frame: dict[str, Any] = {"frame_id": fid}
        if objs:
            frame["gt_boxes"] = [o["box"] for o in objs]
            frame["gt_classes"] = [o["type"] for o in objs]
            frame["gt_num_points"] = [int(o["num_lidar_points_in_box"]) for o in objs]
            frame["gt_difficulty"] = [int(o["difficulty"]) for o in objs]
        names = [WAYMO_NAMES.get(str(n)) for n in dt["name"]]
        keep = np.array([n is not None for n in names], dtype=bool)
        if keep.any():
            cam = np.concatenate([dt["location"], dt["dimensions"], dt["rotation_y"][:, None]],
                                 axis=1)[keep]
            frame["pred_boxes"] = camera_boxes_to_vehicle(cam, T).tolist()
            frame["pred_scores"] = np.asarray(dt["score"], dtype=np.float64)[keep].tolist()
            frame["pred_classes"] = [n for n in names if n is not None]
        frames.append(frame)
    return frames


def waymo_result(cfg, ids: Sequence[str], dt_annos: Sequence[dict],
                 out_dir: Optional[str | Path] = None) -> Optional[dict]:
    """The Waymo AP / APH (:func:`mononerd.eval.waymo.evaluate`'s dict) of the detections
    when ``cfg.data.root`` is a converted Waymo dataset, else None. With ``out_dir`` the
    frames are also written to ``out_dir/waymo_frames.json.gz``."""
    from mononerd.data.waymo import is_waymo_root

    if not ids or not is_waymo_root(cfg.data.root):
        return None
    from mononerd.eval.waymo import evaluate

    frames = detection_frames(cfg.data.root, ids, dt_annos)
    if out_dir is not None:
        write_frames(Path(out_dir) / "waymo_frames.json.gz", frames)
    return evaluate(frames)


def write_frames(path: Path, frames: list) -> None:
    """``{"frames": frames}`` as gzipped JSON (written to a temporary name, then renamed)."""
    tmp = path.with_name(f".{path.name}.tmp")
    with gzip.open(tmp, "wt", encoding="utf-8") as f:
        json.dump({"frames": frames}, f)
    tmp.replace(path)


def format_waymo(result: dict) -> str:
    """The paper's Table 2 layout of a result (:func:`mononerd.eval.waymo.format_table`)."""
    from mononerd.eval.waymo import format_table

    return format_table(result)
