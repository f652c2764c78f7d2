"""Benchmark of ``mononerd.ops.nms_bev`` and ``iou_bev`` on detection-like boxes.

4096 float32 boxes ``(x, y, z, dx, dy, dz, heading)`` clustered like a detector's raw
proposals: 100 objects spread over a 60 m x 60 m field (car to truck sizes, any heading),
each with about 41 proposals jittered in position (sigma 0.3 m), size (+-15%) and heading
(sigma 0.15 rad); scores uniform in [0, 1). Rows: ``nms_bev`` at IoU threshold 0.5 (the
C++ kernel's target is <= 30 ms on 2 threads) and the pairwise ``iou_bev`` of all
4096 x 4096 pairs. Columns: the C++ kernel and the torch path (the batched reference,
which clips every pair whose bounding boxes overlap; its NMS then runs the greedy pass
over the pairs above the threshold on the host).
"""

from __future__ import annotations

import math

import torch

from mononerd.benchmarks import Row, timeit
from mononerd.ops import iou_bev, nms_bev

FULL = dict(objects=100, per_object=41, n=4096)
QUICK = dict(objects=10, per_object=20, n=200)
IOU_THRESHOLD = 0.5


def make_boxes(objects: int, per_object: int, n: int, seed: int = 0
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` clustered boxes [n, 7] (float32) and their scores [n]."""
    g = torch.Generator().manual_seed(seed)
    u = lambda *shape: torch.rand(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    centres = torch.stack([
        60 * u(objects) - 30, 60 * u(objects) - 30, 2 * u(objects) - 1,
        1 + 11 * u(objects), 1.6 + 1.4 * u(objects), 1.5 + 2 * u(objects),
        2 * math.pi * u(objects) - math.pi], dim=1)
    boxes = centres.repeat_interleave(per_object, dim=0)[:n].clone()
    m = boxes.shape[0]
    boxes[:, :3] += 0.3 * torch.randn(m, 3, generator=g, dtype=torch.float64)
    boxes[:, 3:6] *= 0.85 + 0.3 * u(m, 3)
    boxes[:, 6] += 0.15 * torch.randn(m, generator=g, dtype=torch.float64)
    scores = torch.rand(m, generator=g)
    return boxes.float(), scores


def run_nms(boxes: torch.Tensor, scores: torch.Tensor, backend: str) -> torch.Tensor:
    return nms_bev(boxes, scores, IOU_THRESHOLD, backend=backend)


def run_iou(boxes: torch.Tensor, backend: str) -> torch.Tensor:
    return iou_bev(boxes, boxes, backend=backend)


def rows(quick: bool = False) -> list[Row]:
    size = QUICK if quick else FULL
    boxes, scores = make_boxes(**size)
    n = boxes.shape[0]
    case = f"{n} boxes f32, {size['objects']} clusters x ~{size['per_object']}"
    kept = run_nms(boxes, scores, "cpp").numel()
    out: list[Row] = []
    for op, case_, fn, note in (
        ("nms_bev", f"{case}, IoU > {IOU_THRESHOLD}", lambda be: run_nms(boxes, scores, be),
         f"{kept} kept; target <= 30 ms"),
        ("iou_bev", f"{case} -> [{n}, {n}]", lambda be: run_iou(boxes, be), "all pairs"),
    ):
        with torch.no_grad():
            cpp = timeit(lambda fn=fn: fn("cpp"), repeat=3 if quick else 15, warmup=1)
            ref = timeit(lambda fn=fn: fn("torch"), repeat=1 if quick else 3, warmup=1)
        vals = {"cpp": cpp * 1e3, "torch": ref * 1e3, "torch/cpp": ref / cpp}
        out.append(Row(op, case_, "forward", vals, "ms",
                       f"ratio columns: time / cpp time; {note}"))
    return out
