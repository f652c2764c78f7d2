"""pytest-benchmark cases of nms_bev / iou_bev on 4096 clustered boxes (2 threads).

    pytest bench/bench_boxes.py --benchmark-enable

Same inputs as ``mononerd bench --only boxes`` (mononerd/benchmarks/boxes.py).
"""

import pytest
import torch

from mononerd.benchmarks.boxes import FULL, make_boxes, run_iou, run_nms


@pytest.fixture(scope="module")
def boxes():
    return make_boxes(**FULL)


@pytest.mark.parametrize("backend", ["cpp", "torch"])
def test_nms_bev(benchmark, boxes, backend):
    benchmark.group = "nms_bev 4096 clustered boxes"
    with torch.no_grad():
        keep = benchmark.pedantic(run_nms, args=(*boxes, backend),
                                  rounds=10 if backend == "cpp" else 2, iterations=1)
    assert 100 <= keep.numel() < boxes[0].shape[0]


@pytest.mark.parametrize("backend", ["cpp", "torch"])
def test_iou_bev_pairwise(benchmark, boxes, backend):
    benchmark.group = "iou_bev 4096 x 4096"
    with torch.no_grad():
        out = benchmark.pedantic(run_iou, args=(boxes[0], backend),
                                 rounds=5 if backend == "cpp" else 2, iterations=1)
    assert out.shape == (boxes[0].shape[0],) * 2
