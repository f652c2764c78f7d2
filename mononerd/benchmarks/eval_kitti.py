"""Benchmark row of the KITTI evaluator (val-sized: 3769 frames, ~8 GT, ~30 detections)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from mononerd.benchmarks import Row
from mononerd.benchmarks.kitti_annos import make_benchmark_annos, write_annos
from mononerd.eval.kitti import evaluate, evaluate_dirs


def eval_kitti_benchmark_row(
    frames: int = 3769,
    gt_per_frame: float = 8.0,
    dets_per_frame: float = 30.0,
    seed: int = 0,
    with_files: bool = True,
) -> dict:
    """Time the evaluator on a val-sized synthetic set (all classes, metrics, blocks).

    Returns ``{"name", "frames", "gt", "detections", "seconds"}`` (in-memory
    :func:`evaluate`) plus ``"seconds_with_files"`` (:func:`evaluate_dirs` on label
    files written to a temporary directory, parsing included) when ``with_files``.
    """
    gt_annos, dt_annos = make_benchmark_annos(frames, gt_per_frame, dets_per_frame, seed)
    t0 = time.perf_counter()
    evaluate(gt_annos, dt_annos)
    seconds = time.perf_counter() - t0
    row = {
        "name": f"eval-kitti ({frames} frames, 3 classes x 4 metrics x 2 blocks)",
        "frames": frames,
        "gt": int(sum(len(a["name"]) for a in gt_annos)),
        "detections": int(sum(len(a["name"]) for a in dt_annos)),
        "seconds": seconds,
    }
    if with_files:
        with tempfile.TemporaryDirectory() as tmp:
            ids = write_annos(tmp, gt_annos, dt_annos)
            t0 = time.perf_counter()
            evaluate_dirs(Path(tmp) / "label_2", Path(tmp) / "det", Path(tmp) / "val.txt")
            row["seconds_with_files"] = time.perf_counter() - t0
            del ids
    return row


def rows(quick: bool = False) -> list[Row]:
    r = eval_kitti_benchmark_row(frames=200 if quick else 3769)
    case = f"{r['frames']} frames, {r['gt']} GT, {r['detections']} dets"
    vals = {"ours": r["seconds"]}
    note = "all classes x bbox/bev/3d/aos x both overlap blocks, in memory"
    out = [Row("eval_kitti", case, "evaluate", vals, "s", note)]
    if "seconds_with_files" in r:
        out.append(Row("eval_kitti", case, "evaluate_dirs (files parsed)",
                       {"ours": r["seconds_with_files"]}, "s", "target <= 10 s"))
    return out
