"""Synthetic KITTI-like ground truth and detections for timing and testing the evaluator
(:mod:`mononerd.benchmarks.eval_kitti`, ``tests/eval``).

The frames imitate the KITTI val split's statistics (about 8 objects per frame,
mostly cars, some pedestrians / cyclists / vans / DontCare regions) seen by a
KITTI P2 camera (1242 x 375). Detections are noisy copies of the objects (a
range of IoUs around the 0.5 / 0.7 thresholds, some duplicates and flipped
headings) plus random false positives, up to about 30 per frame.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from mononerd.data.kitti_format import KITTI_IMAGE_SHAPE as IMAGE_SHAPE
from mononerd.data.kitti_format import KITTI_P2, write_label_file
from mononerd.geometry import image_boxes_and_truncation, ry_to_alpha, wrap_angle

__all__ = ["make_benchmark_annos", "write_annos"]
_CLASSES = ("Car", "Pedestrian", "Cyclist", "Van", "Truck", "Misc", "Person_sitting", "DontCare")
_CLASS_P = (0.60, 0.12, 0.05, 0.07, 0.03, 0.02, 0.02, 0.09)
# mean (h, w, l) per class
_SIZES = {
    "Car": (1.53, 1.63, 3.88),
    "Pedestrian": (1.76, 0.66, 0.84),
    "Cyclist": (1.74, 0.60, 1.76),
    "Van": (2.20, 1.90, 5.10),
    "Truck": (3.20, 2.60, 10.0),
    "Misc": (1.90, 1.50, 3.60),
    "Person_sitting": (1.25, 0.60, 0.80),
    "DontCare": (1.53, 1.63, 3.88),
}


def _objects(rng: np.random.Generator, names: np.ndarray) -> dict[str, np.ndarray]:
    """Random 3D objects in the camera field of view for the given class names."""
    n = names.size
    mean = np.array([_SIZES[str(c)] for c in names]).reshape(n, 3)
    dims = mean * rng.normal(1.0, 0.07, (n, 3))
    z = rng.uniform(4.0, 60.0, n)
    x = rng.uniform(-0.75, 0.75, n) * z
    y = 1.65 + rng.normal(0.0, 0.08, n)
    ry = rng.uniform(-np.pi, np.pi, n)
    return {"dimensions": dims, "location": np.stack([x, y, z], 1), "rotation_y": ry}


def _finish(names: np.ndarray, obj: dict, rng: np.random.Generator) -> tuple[dict, np.ndarray]:
    """Add 2D boxes (projected 3D boxes, clipped), truncation, occlusion, alpha."""
    boxes = np.concatenate([obj["location"], obj["dimensions"], obj["rotation_y"][:, None]], 1)
    clipped, trunc, ok = image_boxes_and_truncation(KITTI_P2, boxes, IMAGE_SHAPE)
    anno = {
        "name": names,
        "truncated": np.round(trunc, 2),
        "occluded": rng.choice([0, 1, 2], size=names.size, p=[0.6, 0.3, 0.1]),
        "alpha": ry_to_alpha(obj["rotation_y"], obj["location"][:, 0], obj["location"][:, 2]),
        "bbox": np.nan_to_num(clipped),
        "dimensions": obj["dimensions"],
        "location": obj["location"],
        "rotation_y": obj["rotation_y"],
        "score": np.zeros(names.size),
    }
    return anno, ok


def _select(anno: dict, keep: np.ndarray) -> dict:
    return {k: np.asarray(v)[keep] for k, v in anno.items()}


def _split(anno: dict, frame: np.ndarray, frames: int) -> list[dict]:
    """Per-frame annotations from stacked objects with their frame index (order kept)."""
    order = np.argsort(frame, kind="stable")
    anno = _select(anno, order)
    cuts = np.cumsum(np.bincount(frame, minlength=frames))[:-1]
    parts = {k: np.split(v, cuts) for k, v in anno.items()}
    return [{k: parts[k][i] for k in anno} for i in range(frames)]


def make_benchmark_annos(
    frames: int = 3769, gt_per_frame: float = 8.0, dets_per_frame: float = 30.0, seed: int = 0
) -> tuple[list[dict], list[dict]]:
    """``(gt_annos, dt_annos)``: lists of per-frame annotations (deterministic for a seed)."""
    rng = np.random.default_rng(seed)
    n_gt = rng.poisson(gt_per_frame, frames)
    n_det = rng.poisson(dets_per_frame, frames)
    names = rng.choice(np.array(_CLASSES), size=int(n_gt.sum()), p=_CLASS_P)
    gt, ok = _finish(names, _objects(rng, names), rng)
    gt = _select(gt, ok)
    gt_frame = np.repeat(np.arange(frames), n_gt)[ok]
    dc = gt["name"] == "DontCare"
    gt["truncated"][dc], gt["occluded"][dc], gt["alpha"][dc] = -1.0, -1, -10.0
    gt["dimensions"][dc], gt["location"][dc], gt["rotation_y"][dc] = -1.0, -1000.0, -10.0

    # true detections: noisy copies (some duplicated) of the real objects
    real = np.flatnonzero(~dc)
    hit = real[rng.random(real.size) < 0.85]
    hit = np.concatenate([hit, hit[rng.random(hit.size) < 0.15]])
    src_names = gt["name"][hit].copy()
    van = src_names == "Van"
    src_names[van] = np.where(rng.random(van.sum()) < 0.5, "Car", "Van")
    loc = gt["location"][hit].copy()
    z = loc[:, 2:3]
    loc += rng.normal(0.0, 1.0, loc.shape) * (0.01 + 0.006 * z) * np.array([1.0, 0.3, 1.5])
    dims = gt["dimensions"][hit] * rng.normal(1.0, 0.06, (hit.size, 3))
    ry = gt["rotation_y"][hit] + rng.normal(0.0, 0.12, hit.size)
    ry = wrap_angle(ry + np.pi * (rng.random(hit.size) < 0.07))
    true_scores = rng.uniform(0.35, 1.0, hit.size)
    true_frame = gt_frame[hit]

    # false positives up to about n_det detections per frame
    n_fp = np.maximum(n_det - np.bincount(true_frame, minlength=frames), 0)
    fp_frame = np.repeat(np.arange(frames), n_fp)
    fp_names = rng.choice(np.array(_CLASSES[:4]), size=fp_frame.size, p=[0.7, 0.15, 0.08, 0.07])
    fp = _objects(rng, fp_names)
    det_names = np.concatenate([src_names, fp_names])
    obj = {
        "dimensions": np.concatenate([dims, fp["dimensions"]]),
        "location": np.concatenate([loc, fp["location"]]),
        "rotation_y": np.concatenate([ry, fp["rotation_y"]]),
    }
    det, ok = _finish(det_names, obj, rng)
    det["score"] = np.round(np.concatenate([true_scores, rng.uniform(0.0, 0.7, fp_frame.size)]), 4)
    det["truncated"][:] = 0.0
    det["occluded"][:] = 0
    det_frame = np.concatenate([true_frame, fp_frame])[ok]
    return _split(gt, gt_frame, frames), _split(_select(det, ok), det_frame, frames)


def write_annos(
    root: str | os.PathLike, gt_annos: Sequence[dict], dt_annos: Sequence[dict]
) -> list[str]:
    """Write ``root/label_2``, ``root/det`` (with scores) and ``root/val.txt``; returns the ids."""
    root = Path(root)
    (root / "label_2").mkdir(parents=True, exist_ok=True)
    (root / "det").mkdir(parents=True, exist_ok=True)
    ids = [f"{i:06d}" for i in range(len(gt_annos))]
    for fid, gt, dt in zip(ids, gt_annos, dt_annos):
        write_label_file(root / "label_2" / f"{fid}.txt", gt)
        write_label_file(root / "det" / f"{fid}.txt", dt, with_score=True)
    (root / "val.txt").write_text("".join(f + "\n" for f in ids))
    return ids
