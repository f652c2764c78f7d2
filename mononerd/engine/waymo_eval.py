"""The Waymo metrics of an evaluation on a converted Waymo split (``mononerd eval``).

When ``data.root`` is a folder written by ``mononerd convert-waymo``
(:func:`mononerd.data.waymo.is_waymo_root`), :func:`waymo_result` turns the
detections of :func:`mononerd.engine.evaluate.evaluate_model` back into the vehicle
frame and scores them with :func:`mononerd.eval.waymo.evaluate` against the frames'
sidecars. The detections are those of the KITTI detection files (the same boxes, in the
same order) but unrounded: the model's boxes in the camera frame in float64 and its
scores (``exact``, :func:`mononerd.data.kitti_output.kitti_detections`), not the files'
two decimals (up to 0.005 m or rad off per value). Given only the KITTI annotations
(:func:`detection_frames` without ``exact``), the files' values are scored.

- a detection box ``(x, y, z, h, w, l, ry)`` (camera-rect, bottom centre) becomes the
  vehicle box ``(x, y, z, length, width, height, heading)`` with the frame's
  ``Tr_velo_to_cam`` (:func:`mononerd.data.waymo.camera_boxes_to_vehicle`: centre
  exact, heading = the azimuth of the box's length axis); the class ``Car`` (``Van``)
  is ``Vehicle``, ``Pedestrian`` and ``Cyclist`` keep their names, other classes are
  dropped; the score is the model's (the detection file's with ``exact`` left out);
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

from mononerd.fileio import atomic_write

__all__ = ["detection_frames", "format_waymo", "waymo_result", "write_frames"]

def detection_frames(root: str | Path, ids: Sequence[str], dt_annos: Sequence[dict],
                     exact: Optional[Sequence[dict]] = None, split: str = "val") -> list:
    """Frames in the input layout of :func:`mononerd.eval.waymo.evaluate` for the frames
    ``ids`` of the converted dataset at ``root`` and their detections ``dt_annos``
    (KITTI annotations, :mod:`mononerd.data.kitti_format`, with scores).

    ``exact``: per frame, the unrounded ``location``, ``dimensions``, ``rotation_y`` and
    ``score`` of the same detections (row for row,
    :func:`mononerd.data.kitti_output.kitti_detections`); the boxes and scores are taken
    from there, the classes from ``dt_annos``. ``split``: the frames' split (their calib
    files are :func:`mononerd.data.kitti.frame_file`'s).
    """
    from mononerd.data.kitti import frame_file
    from mononerd.data.kitti_format import read_calib
    from mononerd.data.waymo import WAYMO_NAMES, camera_boxes_to_vehicle, read_sidecar

    root = Path(root)
    if exact is not None and len(exact) != len(dt_annos):
        raise ValueError(f"detection_frames: {len(exact)} unrounded detection sets for "
                         f"{len(dt_annos)} frames")
    frames = []
    for i, (fid, dt) in enumerate(zip(ids, dt_annos)):
        side = read_sidecar(root, fid)
        calib = read_calib(frame_file(root, split, "calib", fid))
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
            src = dt if exact is None else exact[i]
            if exact is not None and len(src["score"]) != len(names):
                raise ValueError(f"detection_frames: frame {fid}: {len(src['score'])} "
                                 f"unrounded detections for {len(names)} KITTI lines")
            cam = np.concatenate([src["location"], src["dimensions"],
                                  np.asarray(src["rotation_y"])[:, None]], axis=1)[keep]
            frame["pred_boxes"] = camera_boxes_to_vehicle(cam, T).tolist()
            frame["pred_scores"] = np.asarray(src["score"], dtype=np.float64)[keep].tolist()
            frame["pred_classes"] = [n for n in names if n is not None]
        frames.append(frame)
    return frames


def waymo_result(cfg, ids: Sequence[str], dt_annos: Sequence[dict],
                 out_dir: Optional[str | Path] = None,
                 exact: Optional[Sequence[dict]] = None, split: str = "val") -> Optional[dict]:
    """The Waymo AP / APH (:func:`mononerd.eval.waymo.evaluate`'s dict) of the detections
    when ``cfg.data.root`` is a converted Waymo dataset, else None. ``exact``: the
    unrounded detections (:func:`detection_frames`). With ``out_dir`` the frames are
    also written to ``out_dir/waymo_frames.json.gz``."""
    from mononerd.data.waymo import is_waymo_root

    if not ids or not is_waymo_root(cfg.data.root):
        return None
    from mononerd.eval.waymo import evaluate

    frames = detection_frames(cfg.data.root, ids, dt_annos, exact, split)
    if out_dir is not None:
        write_frames(Path(out_dir) / "waymo_frames.json.gz", frames)
    return evaluate(frames)


def write_frames(path: Path, frames: list) -> None:
    """``{"frames": frames}`` as gzipped JSON (:func:`mononerd.fileio.atomic_write`)."""
    atomic_write(path, gzip.compress(json.dumps({"frames": frames}).encode("utf-8")))


def format_waymo(result: dict) -> str:
    """The paper's Table 2 layout of a result (:func:`mononerd.eval.waymo.format_table`)."""
    from mononerd.eval.waymo import format_table

    return format_table(result)
