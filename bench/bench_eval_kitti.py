"""pytest-benchmark: the KITTI evaluator on a val-sized synthetic set.

3769 frames, about 8 ground-truth objects and 30 detections per frame (made in
memory by :mod:`mononerd.benchmarks.kitti_annos`); all three classes, four metrics
(bbox, bev, 3d, aos), both overlap blocks, AP_R40 and AP_R11. Run with::

    python -m pytest bench/bench_eval_kitti.py --benchmark-enable

The README row comes from ``mononerd.benchmarks.eval_kitti.eval_kitti_benchmark_row()``.
"""

from __future__ import annotations

import pytest

from mononerd.benchmarks.kitti_annos import make_benchmark_annos, write_annos
from mononerd.eval.kitti import evaluate, evaluate_dirs


@pytest.fixture(scope="module")
def val_sized():
    return make_benchmark_annos(frames=3769, gt_per_frame=8.0, dets_per_frame=30.0, seed=0)


def test_eval_kitti_in_memory(benchmark, val_sized):
    gt_annos, dt_annos = val_sized
    results = benchmark.pedantic(evaluate, args=(gt_annos, dt_annos), rounds=3, iterations=1)
    assert set(results) == {"Car", "Car@loose", "Pedestrian", "Pedestrian@loose", "Cyclist",
                            "Cyclist@loose"}  # fmt: skip
    assert 0.0 < results["Car@loose"]["3d"]["R40"]["moderate"] < 100.0


def test_eval_kitti_from_files(benchmark, val_sized, tmp_path_factory):
    root = tmp_path_factory.mktemp("val_sized")
    write_annos(root, *val_sized)
    results = benchmark.pedantic(
        evaluate_dirs,
        args=(root / "label_2", root / "det", root / "val.txt"),
        rounds=3,
        iterations=1,
    )
    assert "Cyclist@loose" in results
