"""The Waymo Open Dataset 3D detection metrics (AP / APH), re-implemented in NumPy.

It gives the numbers of the official metric op
(``waymo_open_dataset.metrics.ops.py_metrics_ops.detection_metrics``, as
OpenPCDet's and CaDDN's ``waymo_eval.py`` call it: Hungarian matcher, 3D boxes,
score cutoffs ``i * 0.01`` for i = 0..99 and 1.0, breakdowns OBJECT_TYPE and
RANGE, difficulty levels 1 and 2), written from the rules of the official C++
sources (``metrics/{iou,matcher,metrics_utils,detection_metrics,
breakdown_generator}.cc``, ``math/polygon2d.cc``) and checked against the op.

Input: a list of frames, each a dict (the layout of ``public.json``)::

    {"frame_id": str,
     "gt_boxes": [[x, y, z, length, width, height, heading], ...],   # vehicle frame, centre
     "gt_classes": ["Vehicle" | "Pedestrian" | "Cyclist", ...],
     "gt_num_points": [int, ...],        # LiDAR points in the box
     "gt_difficulty": [0 | 1 | 2, ...],  # optional; 0 = derive from the points
     "pred_boxes": [[...7...], ...], "pred_scores": [float, ...], "pred_classes": [...]}

A missing key means "none in this frame" (``gt_num_points`` is required when
there are GT boxes; ``gt_difficulty`` defaults to 0). :func:`validate_frame`
checks one frame and returns it as arrays; :func:`make_frame` builds a frame dict
from arrays (what a converter of detections calls).

The rules, in order:

1. *Inputs* are rounded to float32 (the op takes float32), then used as doubles.
2. *GT preprocessing* (the official protocol, ``compute_detection_metrics_main.cc``):
   a GT box with ``num_points <= 0`` is dropped; its difficulty is LEVEL_2 when it
   is labelled 2, or labelled 0 and has <= 5 points, else LEVEL_1.
3. *Shards*: OBJECT_TYPE (one per class, "ALL") and RANGE (per class, the 3D
   distance ``sqrt(x^2 + y^2 + z^2)`` of the box centre in [0, 30), [30, 50),
   [50, inf)). GT and predictions are each put in the shard of their own box.
4. *Matching*, per frame, per shard, per score cutoff ``c`` (predictions with
   ``score >= c``, all GT of both levels): a maximum-weight one-to-one
   assignment (the op's Hungarian matcher) with weights
   ``round(float32(iou) * 1e6)`` for pairs with ``iou >= threshold`` (0 else);
   pairs under the threshold are then dropped. IoU of a prediction and a GT of
   another class is 0. Matching is redone at every cutoff (it need not be
   nested); it changes only where a prediction enters the set. Where a
   connected component of the graph of matchable pairs has one prediction, or
   one GT, and no two equal weights, its maximum-weight matching is unique and
   taken directly; every other component is solved by the op's own algorithm
   (see *Ties* below).
5. *IoU* (``ComputeIoU3d``): rotated BEV intersection (convex clipping) times the
   overlap of the closed z intervals, over ``l w h + l' w' h' - intersection``,
   clamped to [0, 1]; 0 when a length, width or height is <= 0.01 or >= 1e6, or
   the union is <= 1e-6.
6. *Counts* at level L: TP = matched predictions (whatever the GT's level), FP =
   unmatched predictions, FN = unmatched GT of level <= L. Each TP adds its
   heading accuracy ``HA = 1 - d / pi`` to ``sum_ha``, with ``d`` the float32
   difference of the headings wrapped to [-pi, pi), folded into [0, pi]. Counts
   are per frame; frames are summed in list order (the op sums them by
   increasing frame id; the list index is the frame id, as in OpenPCDet), and
   ``sum_ha`` is a float32 sum, per frame in prediction order, then over frames.
7. *Precision/recall* per cutoff (float32): P = TP / (TP + FP), P_H = sum_ha /
   (TP + FP) (0 for 0 / 0), R = TP / (TP + FN) (0 for 0 / 0); both precisions
   are 1 where R = 0.
8. *AP* (:func:`average_precision`, ``ComputeMeanAveragePrecision`` with the
   recall gap 0.05): best precision per recall, with (R 0, P 1) added; from
   high to low recall a running max of precision, inserting points every 0.05
   in gaps wider than 0.05 (with the precision of the higher recalls); the
   recall-0 point takes the precision of the point before it; trapezoid rule.
   APH is the same with P_H.

*Ties* in the assignment (several maximum-weight matchings, e.g. with exact
copies of a box) are broken as the op breaks them: :func:`_op_hungarian` runs
the op's Kuhn-Munkres solver (``metrics/hungarian.cc``) step by step, in the
same order of operations, on the matrix the op builds (``metrics/matcher.cc``):
rows = the frame's predictions of the shard with ``score >= c``, columns = its
GT of the shard, both in input order, zero-padded to a square. That whole
matrix is used, not only the tied component: a prediction that matches
nothing still takes a column in the solver and so can decide a tie elsewhere
in the frame. It runs for every component with several predictions and
several GT, or with equal weights, once per distinct set of the frame's
predictions in the shard. Scores are used as given (no sigmoid; OpenPCDet
applies one outside the op when a score is > 1).
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
import sys
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Sequence, Union

import numpy as np

__all__ = [
    "CLASSES",
    "IOU_THRESHOLDS",
    "LEVELS",
    "RANGES",
    "SCORE_CUTOFFS",
    "WaymoFormatError",
    "average_precision",
    "box_iou_3d",
    "evaluate",
    "format_table",
    "gt_difficulty_levels",
    "heading_accuracy",
    "load_frames",
    "make_frame",
    "range_buckets",
    "validate_frame",
]

CLASSES = ("Vehicle", "Pedestrian", "Cyclist")
#: IoU thresholds per class; Vehicle is evaluated at both (the paper's Table 2).
IOU_THRESHOLDS = {"Vehicle": (0.7, 0.5), "Pedestrian": (0.5,), "Cyclist": (0.5,)}
LEVELS = ("LEVEL_1", "LEVEL_2")
RANGES = ("ALL", "[0, 30)", "[30, 50)", "[50, +inf)")
#: The op's 101 score cutoffs: i * 0.01 (double) for i < 100, then 1.0, as float32.
SCORE_CUTOFFS = np.array([i * 0.01 for i in range(100)] + [1.0], dtype=np.float32)
NUM_CUTOFFS = SCORE_CUTOFFS.size
RECALL_DELTA = np.float32(0.05)  # Config.desired_recall_delta (proto default)

_MIN_BOX_DIM = 1e-2
_MAX_BOX_DIM = 1e6
_EPSILON = 1e-6
_MAX_IOU = 1000 * 1000  # the matcher's weight quantisation
_FRAME_KEYS = ("frame_id", "gt_boxes", "gt_classes", "gt_num_points", "gt_difficulty",
               "pred_boxes", "pred_scores", "pred_classes")


class WaymoFormatError(ValueError):
    """A frame that does not follow the input layout (names the frame and the key)."""


# ----------------------------------------------------------------------------- input
def _where(index: Optional[int], frame_id: Any) -> str:
    """``frame 3 (frame_id 'abc')``: how errors name a frame."""
    if index is None:
        return "frame" if frame_id is None else f"frame_id {frame_id!r}"
    return f"frame {index}" + ("" if frame_id is None else f" (frame_id {frame_id!r})")


def _float_array(value: Any, key: str, where: str, shape_tail: tuple) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise WaymoFormatError(f"{where}: {key}: not numbers ({exc})") from None
    if arr.size == 0:
        arr = arr.reshape((0,) + shape_tail)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        want = "[N" + "".join(f", {d}" for d in shape_tail) + "]"
        raise WaymoFormatError(f"{where}: {key}: expected shape {want}, got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise WaymoFormatError(f"{where}: {key}: NaN or inf at index {bad}")
    with np.errstate(over="ignore"):
        arr32 = arr.astype(np.float32)
    if not np.all(np.isfinite(arr32)):
        bad = np.argwhere(~np.isfinite(arr32))[0].tolist()
        raise WaymoFormatError(f"{where}: {key}: value at index {bad} overflows float32")
    return arr32


def _classes(value: Any, key: str, where: str) -> np.ndarray:
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise WaymoFormatError(f"{where}: {key}: expected a list of class names")
    out = []
    for i, name in enumerate(value):
        if name not in CLASSES:
            raise WaymoFormatError(
                f"{where}: {key}[{i}]: unknown class {name!r} (expected one of {CLASSES})")
        out.append(CLASSES.index(name))
    return np.asarray(out, dtype=np.int64)


def _int_array(value: Any, key: str, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:  # pragma: no cover - ragged input
        raise WaymoFormatError(f"{where}: {key}: not integers ({exc})") from None
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or (
            np.issubdtype(arr.dtype, np.floating) and np.all(np.isfinite(arr))
            and np.all(arr == np.round(arr)))) or arr.dtype == np.bool_:
        raise WaymoFormatError(f"{where}: {key}: expected a list of integers, got {value!r:.80}")
    return arr.astype(np.int64)


def validate_frame(frame: Mapping[str, Any], index: Optional[int] = None) -> dict:
    """Check one frame dict and return it as arrays.

    Returns ``{"frame_id": str, "gt_boxes": float32 [N, 7], "gt_classes": int64 [N]
    (index into :data:`CLASSES`), "gt_num_points": int64 [N], "gt_difficulty":
    int64 [N], "pred_boxes": float32 [M, 7], "pred_scores": float32 [M],
    "pred_classes": int64 [M]}``. Missing keys give empty arrays (and difficulty
    0). Raises :class:`WaymoFormatError` naming the frame (``index`` and
    ``frame_id``) and the key for: an unknown key, a wrong shape, NaN or inf (or a
    value beyond float32), an unknown class name, a negative length, width,
    height or point count, a difficulty outside {0, 1, 2}, lists of different
    lengths, GT boxes without ``gt_num_points``.
    """
    if not isinstance(frame, Mapping):
        raise WaymoFormatError(
            f"{_where(index, None)}: expected a dict, got {type(frame).__name__}")
    frame_id = frame.get("frame_id", None if index is None else str(index))
    where = _where(index, frame_id)
    unknown = sorted(set(frame) - set(_FRAME_KEYS))
    if unknown:
        raise WaymoFormatError(f"{where}: unknown key(s) {unknown} (expected {_FRAME_KEYS})")
    out: dict[str, Any] = {"frame_id": "" if frame_id is None else str(frame_id)}
    for side in ("gt", "pred"):
        boxes = _float_array(frame.get(f"{side}_boxes", []), f"{side}_boxes", where, (7,))
        neg = np.argwhere(boxes[:, 3:6] < 0)
        if neg.size:
            i, j = neg[0]
            raise WaymoFormatError(f"{where}: {side}_boxes[{i}]: negative "
                                   f"{('length', 'width', 'height')[j]} {boxes[i, 3 + j]}")
        classes = _classes(frame.get(f"{side}_classes", []), f"{side}_classes", where)
        if classes.size != boxes.shape[0]:
            raise WaymoFormatError(f"{where}: {side}_classes: {classes.size} entries for "
                                   f"{boxes.shape[0]} {side}_boxes")
        out[f"{side}_boxes"] = boxes
        out[f"{side}_classes"] = classes
    n, m = out["gt_boxes"].shape[0], out["pred_boxes"].shape[0]
    scores = _float_array(frame.get("pred_scores", []), "pred_scores", where, ())
    if scores.size != m:
        raise WaymoFormatError(f"{where}: pred_scores: {scores.size} entries for {m} pred_boxes")
    out["pred_scores"] = scores
    if "gt_num_points" not in frame and n:
        raise WaymoFormatError(f"{where}: gt_num_points: missing, needed for {n} gt_boxes")
    points = _int_array(frame.get("gt_num_points", []), "gt_num_points", where)
    diff = _int_array(frame.get("gt_difficulty", np.zeros(n, dtype=np.int64)),
                      "gt_difficulty", where)
    for key, arr in (("gt_num_points", points), ("gt_difficulty", diff)):
        if arr.size != n:
            raise WaymoFormatError(f"{where}: {key}: {arr.size} entries for {n} gt_boxes")
    if points.size and points.min() < 0:
        i = int(np.argmin(points))
        raise WaymoFormatError(f"{where}: gt_num_points[{i}]: negative ({points[i]})")
    bad = np.flatnonzero((diff < 0) | (diff > 2))
    if bad.size:
        raise WaymoFormatError(f"{where}: gt_difficulty[{bad[0]}]: {diff[bad[0]]} is not "
                               "0 (from the points), 1 or 2")
    out["gt_num_points"] = points
    out["gt_difficulty"] = diff
    return out


def make_frame(frame_id: str, *, gt_boxes: Any = None, gt_classes: Any = None,
               gt_num_points: Any = None, gt_difficulty: Any = None, pred_boxes: Any = None,
               pred_scores: Any = None, pred_classes: Any = None) -> dict:
    """One frame in the input layout of :func:`evaluate`, from arrays or lists.

    Boxes are vehicle-frame ``[x, y, z, length, width, height, heading]`` (box
    centre), classes are names from :data:`CLASSES`. ``None`` means none (or, for
    ``gt_difficulty``, all 0 = derive from the points). The frame is validated
    (:func:`validate_frame`) and returned as a JSON-serialisable dict of lists;
    keys of empty sides are left out.
    """
    raw = {"frame_id": str(frame_id)}
    for key, value in (("gt_boxes", gt_boxes), ("gt_classes", gt_classes),
                       ("gt_num_points", gt_num_points), ("gt_difficulty", gt_difficulty),
                       ("pred_boxes", pred_boxes), ("pred_scores", pred_scores),
                       ("pred_classes", pred_classes)):
        if value is not None:
            raw[key] = value.tolist() if isinstance(value, np.ndarray) else list(value)
    v = validate_frame(raw)
    out: dict[str, Any] = {"frame_id": v["frame_id"]}
    if v["gt_boxes"].shape[0]:
        out["gt_boxes"] = np.asarray(raw["gt_boxes"], dtype=np.float64).tolist()
        out["gt_classes"] = [CLASSES[c] for c in v["gt_classes"]]
        out["gt_num_points"] = v["gt_num_points"].tolist()
        out["gt_difficulty"] = v["gt_difficulty"].tolist()
    if v["pred_boxes"].shape[0]:
        out["pred_boxes"] = np.asarray(raw["pred_boxes"], dtype=np.float64).tolist()
        out["pred_scores"] = np.asarray(raw["pred_scores"], dtype=np.float64).tolist()
        out["pred_classes"] = [CLASSES[c] for c in v["pred_classes"]]
    return out


def load_frames(path: Union[str, Path]) -> list:
    """Frames from a JSON file (``.json`` or ``.json.gz``): ``{"frames": [...]}`` or a list."""
    path = Path(path)
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt", encoding="utf-8") as f:
            data = json.load(f)
    except FileNotFoundError:
        raise WaymoFormatError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as exc:
        raise WaymoFormatError(f"{path}: not a JSON file ({exc})") from None
    if isinstance(data, dict):
        if "frames" not in data:
            raise WaymoFormatError(f"{path}: a JSON object without a 'frames' list")
        data = data["frames"]
    if not isinstance(data, list):
        raise WaymoFormatError(f"{path}: 'frames' must be a list, got {type(data).__name__}")
    return data


# ----------------------------------------------------------------------------- rules
def gt_difficulty_levels(num_points: np.ndarray, difficulty: np.ndarray) -> np.ndarray:
    """The official tool's GT level: 2 if labelled 2, or labelled 0 with <= 5 points; else 1."""
    num_points = np.asarray(num_points)
    difficulty = np.asarray(difficulty)
    return np.where((difficulty == 2) | ((difficulty == 0) & (num_points <= 5)), 2, 1)


def range_buckets(boxes: np.ndarray) -> np.ndarray:
    """RANGE shard of boxes ``[..., 7]``: 0, 1, 2 for a 3D centre distance in [0, 30),
    [30, 50), [50, inf) (double precision from the float32 values)."""
    b = np.asarray(boxes, dtype=np.float32).astype(np.float64)
    r = np.sqrt(b[..., 0] * b[..., 0] + b[..., 1] * b[..., 1] + b[..., 2] * b[..., 2])
    return np.where(r < 30.0, 0, np.where(r < 50.0, 1, 2))


def _normalize_angle(a: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi) the way the op does (``PositiveModulo`` in double)."""
    y = 2.0 * math.pi
    x = a + math.pi
    mod = x - np.trunc(x * (1.0 / y)) * y
    shifted = y + mod
    mod = np.where(mod >= 0, mod, np.where(shifted >= y, 0.0, shifted))
    return mod - math.pi


def heading_accuracy(pred_heading: np.ndarray, gt_heading: np.ndarray) -> np.ndarray:
    """The op's heading accuracy (float32): ``1 - d / pi``, clamped to [0, 1], with
    ``d = |wrap(a) - wrap(b)|`` (float32), replaced by ``2 pi - d`` when > pi."""
    pd = _normalize_angle(np.asarray(pred_heading, dtype=np.float32).astype(np.float64))
    gt = _normalize_angle(np.asarray(gt_heading, dtype=np.float32).astype(np.float64))
    d = np.abs(pd.astype(np.float32) - gt.astype(np.float32))
    d = np.where(d.astype(np.float64) > math.pi,
                 (2.0 * math.pi - d.astype(np.float64)).astype(np.float32), d)
    ha = np.minimum(1.0, np.maximum(0.0, 1.0 - d.astype(np.float64) / math.pi))
    return ha.astype(np.float32)


def box_iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The op's 3D IoU of boxes ``[..., 7]`` element-wise (broadcast), as float32.

    Inputs are rounded to float32 first. Intersection = rotated BEV intersection
    area (:func:`mononerd.geometry.rect_intersection_paired`, double precision)
    x overlap of the closed z intervals; union = ``l w h + l' w' h' -
    intersection``; IoU clamped to [0, 1]. 0 when any length, width or height of
    either box is <= 0.01 or >= 1e6, or the union is <= 1e-6.
    """
    from mononerd.geometry import rect_intersection_paired

    a = np.asarray(a, dtype=np.float32).astype(np.float64)
    b = np.asarray(b, dtype=np.float32).astype(np.float64)
    shape = np.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    a = np.broadcast_to(a, shape + (7,)).reshape(-1, 7)
    b = np.broadcast_to(b, shape + (7,)).reshape(-1, 7)
    dims = np.concatenate([a[:, 3:6], b[:, 3:6]], axis=1)
    ok = np.all(dims > _MIN_BOX_DIM, axis=1) & np.all(dims < _MAX_BOX_DIM, axis=1)
    zmin = np.maximum(a[:, 2] - a[:, 5] * 0.5, b[:, 2] - b[:, 5] * 0.5)
    zmax = np.minimum(a[:, 2] + a[:, 5] * 0.5, b[:, 2] + b[:, 5] * 0.5)
    ok &= zmin <= zmax
    iou = np.zeros(a.shape[0], dtype=np.float64)
    idx = np.flatnonzero(ok)
    if idx.size:
        ra, rb = a[idx][:, [0, 1, 3, 4, 6]], b[idx][:, [0, 1, 3, 4, 6]]
        inter = rect_intersection_paired(ra, rb) * (zmax[idx] - zmin[idx])
        va = a[idx, 3] * a[idx, 4] * a[idx, 5]
        vb = b[idx, 3] * b[idx, 4] * b[idx, 5]
        union = va + vb - inter
        with np.errstate(divide="ignore", invalid="ignore"):
            val = np.where(union > _EPSILON, inter / union, 0.0)
        iou[idx] = np.clip(val, 0.0, 1.0)
    return iou.astype(np.float32).reshape(shape)


def average_precision(precisions: Sequence[float], recalls: Sequence[float],
                      delta: float = 0.05) -> float:
    """The op's AP (``ComputeMeanAveragePrecision``), in float32 like the op.

    ``precisions[i], recalls[i]``: one point per score cutoff. Keeps the best
    precision per recall (with the point recall 0 -> precision 1 added), sweeps
    from high to low recall with a running max of precision, inserting a point
    every ``delta`` in gaps wider than ``delta + 1e-6`` (carrying the precision
    of the higher recalls), gives the recall-0 point the precision of the point
    before it and integrates with the trapezoid rule.
    """
    f32 = np.float32
    p = np.asarray(precisions, dtype=np.float32)
    r = np.asarray(recalls, dtype=np.float32)
    if p.shape != r.shape:
        raise ValueError(f"precisions {p.shape} and recalls {r.shape} differ in shape")
    if p.size == 0:
        return 0.0
    best: dict[float, float] = {0.0: 1.0}
    for pi, ri in zip(p.tolist(), r.tolist()):
        best[ri] = max(best.get(ri, 0.0), pi)
    delta32 = f32(delta)
    gap = f32(delta32 + f32(1e-6))
    keys = sorted(best)
    last = f32(keys[0])
    max_p = f32(0.0)
    curve: list[tuple[float, float]] = []  # (precision, recall), recall decreasing
    for rk in reversed(keys):
        rk32 = f32(rk)
        while f32(last - rk32) > gap:
            last = f32(last - delta32)
            curve.append((max_p, last))
        max_p = max(f32(best[rk]), max_p)
        curve.append((max_p, rk32))
        last = rk32
    if len(curve) >= 2:
        curve[-1] = (curve[-2][0], curve[-1][1])
    ap = f32(0.0)
    for (p0, r0), (p1, r1) in zip(curve[:-1], curve[1:]):
        term = 0.5 * float(f32(r0 - r1)) * float(f32(p0 + p1))
        ap = f32(float(ap) + term)
    return float(ap)


# ----------------------------------------------------------------------------- core
_CLASS_INDEX = {name: i for i, name in enumerate(CLASSES)}


def _gather(frames: Sequence[Mapping[str, Any]]) -> Optional[dict]:
    """All frames' lists concatenated and checked in bulk, or None where any check
    fails (the caller then runs :func:`validate_frame` frame by frame, which names
    the frame and key)."""
    lists: dict[str, list] = {k: [] for k in _FRAME_KEYS[1:]}
    n_gt, n_pred = [], []
    keys = set(_FRAME_KEYS)
    for f in frames:
        if not isinstance(f, Mapping) or not keys.issuperset(f):
            return None
        sizes = {}
        for key in _FRAME_KEYS[1:]:
            v = f.get(key)
            if v is None:
                sizes[key] = None
                continue
            if isinstance(v, np.ndarray):
                v = v.tolist()
            if not isinstance(v, (list, tuple)):
                return None
            sizes[key] = len(v)
            lists[key].extend(v)
        ng = sizes["gt_boxes"] or 0
        npd = sizes["pred_boxes"] or 0
        for key in ("gt_classes", "gt_num_points"):
            if (sizes[key] or 0) != ng:
                return None
        if sizes["gt_difficulty"] is None:
            lists["gt_difficulty"].extend([0] * ng)
        elif sizes["gt_difficulty"] != ng:
            return None
        if (sizes["pred_scores"] or 0) != npd or (sizes["pred_classes"] or 0) != npd:
            return None
        n_gt.append(ng)
        n_pred.append(npd)
    out: dict[str, Any] = {"n_gt": np.asarray(n_gt, dtype=np.int64),
                           "n_pred": np.asarray(n_pred, dtype=np.int64)}
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            for side in ("gt", "pred"):
                b = np.asarray(lists[f"{side}_boxes"], dtype=np.float64)
                b = b.reshape(0, 7) if b.size == 0 else b
                if b.ndim != 2 or b.shape[1] != 7 or not np.all(np.isfinite(b)):
                    return None
                b32 = b.astype(np.float32)
                if not np.all(np.isfinite(b32)) or np.any(b32[:, 3:6] < 0):
                    return None
                out[f"{side}_boxes"] = b32
                out[f"{side}_classes"] = np.asarray(
                    [_CLASS_INDEX[c] for c in lists[f"{side}_classes"]], dtype=np.int64)
            sc = np.asarray(lists["pred_scores"], dtype=np.float64)
            if sc.ndim != 1 or not np.all(np.isfinite(sc)) or not np.all(
                    np.isfinite(sc.astype(np.float32))):
                return None
            out["pred_scores"] = sc.astype(np.float32)
            for key in ("gt_num_points", "gt_difficulty"):
                a = np.asarray(lists[key])
                if a.size == 0:
                    a = np.zeros(0, dtype=np.int64)
                if a.ndim != 1 or a.dtype == np.bool_:
                    return None
                if not np.issubdtype(a.dtype, np.integer):
                    if not np.issubdtype(a.dtype, np.floating) or not np.all(
                            np.isfinite(a)) or not np.all(a == np.round(a)):
                        return None
                out[key] = a.astype(np.int64)
    except (TypeError, ValueError, KeyError, OverflowError):
        return None
    if np.any(out["gt_num_points"] < 0) or np.any(
            (out["gt_difficulty"] < 0) | (out["gt_difficulty"] > 2)):
        return None
    return out


class _Flat:
    """All frames' objects as flat arrays (GT with points <= 0 removed), frame order."""

    def __init__(self, frames: Sequence[Mapping[str, Any]]):
        if isinstance(frames, (str, bytes, Mapping)) or not isinstance(frames, Sequence):
            raise WaymoFormatError("frames: expected a list of frame dicts")
        seen: dict[str, int] = {}
        for i, f in enumerate(frames):
            fid = str(f.get("frame_id", i)) if isinstance(f, Mapping) else str(i)
            if fid in seen:
                raise WaymoFormatError(f"{_where(i, fid)}: frame_id: the same as "
                                       f"frame {seen[fid]}")
            seen[fid] = i
        data = _gather(frames)
        if data is None:  # something is wrong: find it, frame by frame
            for i, f in enumerate(frames):
                validate_frame(f, i)
            raise WaymoFormatError("frames: inconsistent types across frames "
                                   "(each frame is valid on its own)")
        self.num_frames = len(frames)
        g_frame = np.repeat(np.arange(self.num_frames), data["n_gt"])
        g_box = data["gt_boxes"]
        g_pts = data["gt_num_points"]
        keep = g_pts > 0
        self.g_frame = g_frame[keep]
        self.g_box = g_box[keep].astype(np.float64)
        self.g_cls = data["gt_classes"][keep]
        self.g_level = gt_difficulty_levels(g_pts[keep], data["gt_difficulty"][keep])
        self.g_bucket = range_buckets(g_box[keep])
        self.p_frame = np.repeat(np.arange(self.num_frames), data["n_pred"])
        p_box = data["pred_boxes"]
        self.p_box = p_box.astype(np.float64)
        self.p_cls = data["pred_classes"]
        self.p_score = data["pred_scores"]
        # prediction p takes part at cutoff i iff score >= cutoff[i] iff i < p_k
        self.p_k = np.searchsorted(SCORE_CUTOFFS, self.p_score, side="right").astype(np.int64)
        self.p_bucket = range_buckets(p_box)


def _same_frame_pairs(p_frame: np.ndarray, g_frame: np.ndarray, num_frames: int,
                      chunk: int = 1 << 20):
    """Yield ``(p_idx, g_idx)`` chunks of all pairs in the same frame (inputs sorted)."""
    g_count = np.bincount(g_frame, minlength=num_frames)
    g_start = np.concatenate([[0], np.cumsum(g_count)[:-1]])
    per_pred = g_count[p_frame]
    ends = np.cumsum(per_pred)
    start = 0
    while start < p_frame.size:
        base = ends[start - 1] if start else 0
        stop = int(np.searchsorted(ends, base + chunk, side="right"))
        stop = max(stop, start + 1)
        n = per_pred[start:stop]
        total = int(n.sum())
        if total:
            p_idx = np.repeat(np.arange(start, stop), n)
            offs = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
            g_idx = g_start[p_frame[p_idx]] + offs
            yield p_idx, g_idx
        start = stop


def _candidate_ious(P: np.ndarray, G: np.ndarray, p_frame, g_frame, num_frames):
    """IoU (float32) of all same-frame pairs that can overlap: ``(p, g, iou)``."""
    out_p, out_g, out_iou = [], [], []
    rp = 0.5 * np.hypot(P[:, 3], P[:, 4])
    rg = 0.5 * np.hypot(G[:, 3], G[:, 4])
    for p, g in _same_frame_pairs(p_frame, g_frame, num_frames):
        d2 = (P[p, 0] - G[g, 0]) ** 2 + (P[p, 1] - G[g, 1]) ** 2
        rr = rp[p] + rg[g]
        near = (d2 <= rr * rr * (1.0 + 1e-6)) & (
            np.abs(P[p, 2] - G[g, 2]) <= 0.5 * (P[p, 5] + G[g, 5]) * (1.0 + 1e-9))
        p, g = p[near], g[near]
        iou = box_iou_3d(P[p], G[g])
        pos = iou > 0
        out_p.append(p[pos])
        out_g.append(g[pos])
        out_iou.append(iou[pos])
    if not out_p:
        return (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))
    return np.concatenate(out_p), np.concatenate(out_g), np.concatenate(out_iou)


def _add_tight(e: list, li: int, ly: list, idx: int, tight: list, tight_parent: list,
               in_tight: list) -> None:
    """Append to ``tight`` the columns ``j`` not yet in it with ``li + ly[j] == e[j]``
    (increasing ``j``), each with ``idx`` (its row's index in the tree) in ``tight_parent``."""
    for j, ej in enumerate(e):
        if not in_tight[j] and li + ly[j] == ej:
            in_tight[j] = True
            tight.append(j)
            tight_parent.append(idx)


def _op_hungarian(weights: list, n_rows: int, n_cols: int) -> list:
    """The op's assignment solver (Kuhn-Munkres, ``metrics/hungarian.cc``), step by step.

    ``weights``: ``n_rows`` lists of ``n_cols`` non-negative ints (rows = the
    predictions, columns = the GT, in the op's order), padded with zeros to the
    square ``n x n``, ``n = max(n_rows, n_cols)``. Maximises the weight sum:
    labels ``lx[i] = max_j w[i][j]``, ``ly = 0``; for each unmatched row in
    increasing order, an alternating tree from it: columns tight (``lx[i] + ly[j]
    == w[i][j]``) to the tree's rows are taken in the order found (rows in tree
    order, columns in increasing order), a matched one adds its row to the tree;
    when no tight column is left, the labels change by the least slack ``a``
    (``lx -= a`` on the tree's rows, ``ly += a`` on its columns) and the tight
    columns are listed anew; a free column ends the tree and the path back to
    the root is flipped. The same order of operations as the op, so that of
    several assignments of equal weight it returns the op's.

    Returns ``match[i]``: the column of row ``i``, or -1 for a padding column.
    """
    n = max(n_rows, n_cols)
    edge = [list(r) + [0] * (n - n_cols) for r in weights] + [[0] * n] * (n - n_rows)
    lx = [max(r) for r in edge]
    ly = [0] * n
    col_of = [-1] * n  # row -> column
    row_of = [-1] * n  # column -> row
    for root in range(n):  # a matched row stays matched: the first free row is the next
        if col_of[root] != -1:
            continue
        rows_t = [root]                   # the tree's rows (S), root first
        in_t = [False] * n                # the tree's columns (T) ...
        t_cols, t_parent = [], []         # ... in order, with their rows' index in S
        tight, tight_parent = [], []      # columns tight to S (N), in order found
        in_tight = [False] * n

        _add_tight(edge[root], lx[root], ly, 0, tight, tight_parent, in_tight)
        while True:
            if len(tight) == len(t_cols):  # T is a subset of N: N == T
                a = min(lx[i] + ly[j] - edge[i][j] for i in rows_t
                        for j in range(n) if not in_t[j])
                for i in rows_t:
                    lx[i] -= a
                for j in t_cols:
                    ly[j] += a
                tight.clear()
                tight_parent.clear()
                in_tight[:] = [False] * n
                for idx, i in enumerate(rows_t):
                    _add_tight(edge[i], lx[i], ly, idx, tight, tight_parent, in_tight)
            jj = next(k for k, j in enumerate(tight) if not in_t[j])
            j = tight[jj]
            in_t[j] = True
            t_cols.append(j)
            t_parent.append(tight_parent[jj])
            z = row_of[j]
            if z == -1:
                break
            rows_t.append(z)
            _add_tight(edge[z], lx[z], ly, len(rows_t) - 1, tight, tight_parent, in_tight)
        for k in range(len(t_cols) - 1, -1, -1):  # flip the path: free column -> root
            if t_cols[k] == j:
                ii = t_parent[k]
                i = rows_t[ii]
                nxt = col_of[i]
                col_of[i] = j
                row_of[j] = i
                j = nxt
                if ii == 0:
                    break
    return [c if c < n_cols else -1 for c in col_of[:n_rows]]


def _match_records(p_k: np.ndarray, p_group: np.ndarray, g_group: np.ndarray,
                   ep: np.ndarray, eg: np.ndarray, ew: np.ndarray):
    """Matches over all cutoffs, as records ``(p, g, lo, hi)``: prediction ``p`` is
    matched to GT ``g`` at cutoff indices ``lo <= i < hi``.

    ``p_k``: per prediction, the number of cutoffs it is present at (cutoff ``i``
    iff ``i < p_k``); ``p_group`` / ``g_group``: the matching group (frame and
    shard) of each prediction / GT, in the op's order; ``ep, eg, ew``: the matchable pairs (IoU
    >= threshold, same group) and their integer weights. The op solves one
    assignment per group and cutoff over all its predictions (rows) and GT
    (columns). Where a connected component of the graph of matchable pairs has
    one maximum-weight matching, that is what the op finds; it is taken directly
    for a component with one prediction (its best GT) or one GT (its best present
    prediction, per cutoff) and no two equal weights. Every other component
    (several predictions and several GT, or equal weights) is solved as the op
    does: :func:`_op_hungarian` on its group's whole matrix (every prediction
    present at the cutoff and every GT of the group, zero weights included:
    they decide ties too), once per distinct set of the group's predictions at
    the cutoffs where a prediction of such a component is present.
    """
    z = np.zeros(0, np.int64)
    if ep.size == 0:
        return z, z, z, z
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_p, n_g = p_k.size, g_group.size
    n = n_p + n_g
    graph = coo_matrix((np.ones(ep.size, np.int8), (ep, n_p + eg)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    comp = label[ep]
    order = np.lexsort((ew, comp))
    ep, eg, ew, comp = ep[order], eg[order], ew[order], comp[order]
    starts = np.flatnonzero(np.r_[True, comp[1:] != comp[:-1]])
    sizes = np.diff(np.r_[starts, comp.size])
    n_preds = np.bincount(label[:n_p], minlength=label.max() + 1)[comp[starts]]
    n_gts = np.bincount(label[n_p:], minlength=label.max() + 1)[comp[starts]]
    # equal weights within a component (edges sorted by component, then weight)
    same_w = np.r_[False, (comp[1:] == comp[:-1]) & (ew[1:] == ew[:-1])]
    has_tie = np.add.reduceat(same_w, starts) > 0
    solve = has_tie | ((n_preds > 1) & (n_gts > 1))

    rec = []
    # one prediction, distinct weights: its best GT, while the prediction is present
    sp = np.repeat((n_preds == 1) & ~solve, sizes)
    if np.any(sp):
        e_p, e_g, e_c = ep[sp], eg[sp], comp[sp]
        last = np.r_[e_c[1:] != e_c[:-1], True]  # the largest weight of each component
        bp, bg = e_p[last], e_g[last]
        rec.append((bp, bg, np.zeros_like(bp), p_k[bp]))
    rows_p, rows_g, rows_lo, rows_hi = [], [], [], []
    ep_l, eg_l, ew_l, k_l = ep.tolist(), eg.tolist(), ew.tolist(), p_k[ep].tolist()
    # one GT, distinct weights: at each cutoff the best present prediction takes it
    for ci in np.flatnonzero((n_gts == 1) & (n_preds > 1) & ~solve).tolist():
        s, e = int(starts[ci]), int(starts[ci] + sizes[ci])
        g = eg_l[s]
        best_w, best_p, hi = 0, -1, 0
        for k, w, p in sorted(zip(k_l[s:e], ew_l[s:e], ep_l[s:e]), reverse=True):
            if k <= 0:
                break
            if k != hi:  # the set of predictions changes below cutoff hi
                if best_p >= 0:
                    rows_p.append(best_p)
                    rows_g.append(g)
                    rows_lo.append(k)
                    rows_hi.append(hi)
                hi = k
            if w > best_w:
                best_w, best_p = w, p
        if best_p >= 0:
            rows_p.append(best_p)
            rows_g.append(g)
            rows_lo.append(0)
            rows_hi.append(hi)
    if np.any(solve):
        comp_solved = np.zeros(label.max() + 1, bool)
        comp_solved[comp[starts[solve]]] = True
        e_grp = p_group[ep]
        groups = np.unique(e_grp[comp_solved[comp]])
        p_ord = np.argsort(p_group, kind="stable")
        g_ord = np.argsort(g_group, kind="stable")
        e_ord = np.argsort(e_grp, kind="stable")
        p_lo, p_hi = (np.searchsorted(p_group[p_ord], groups, side=s) for s in ("left", "right"))
        g_lo, g_hi = (np.searchsorted(g_group[g_ord], groups, side=s) for s in ("left", "right"))
        e_lo, e_hi = (np.searchsorted(e_grp[e_ord], groups, side=s) for s in ("left", "right"))
        lab_l = label.tolist()
        solved_l = comp_solved.tolist()
        pk_all = p_k.tolist()
        for gi in range(groups.size):
            rows = p_ord[p_lo[gi]:p_hi[gi]].tolist()  # increasing index = the op's order
            cols = g_ord[g_lo[gi]:g_hi[gi]].tolist()
            col_at = {g: c for c, g in enumerate(cols)}
            w_of: dict = {}
            for x in e_ord[e_lo[gi]:e_hi[gi]].tolist():
                w_of.setdefault(ep_l[x], {})[col_at[eg_l[x]]] = ew_l[x]
            # cutoffs where a prediction of a solved component is present
            top = max(pk_all[p] for p in rows if p in w_of and solved_l[lab_l[p]])
            levels = sorted({pk_all[p] for p in rows if 0 < pk_all[p] <= top}, reverse=True)
            for j, kj in enumerate(levels):
                lo = levels[j + 1] if j + 1 < len(levels) else 0
                present = [p for p in rows if pk_all[p] >= kj]
                mat = []
                for p in present:
                    r = [0] * len(cols)
                    for c, w in w_of.get(p, {}).items():
                        r[c] = w
                    mat.append(r)
                for p, r, c in zip(present, mat, _op_hungarian(mat, len(present), len(cols))):
                    if c >= 0 and r[c] > 0 and solved_l[lab_l[p]]:
                        rows_p.append(p)
                        rows_g.append(cols[c])
                        rows_lo.append(lo)
                        rows_hi.append(kj)
    if rows_p:
        rec.append((np.asarray(rows_p), np.asarray(rows_g), np.asarray(rows_lo),
                    np.asarray(rows_hi)))
    if not rec:
        return z, z, z, z
    return tuple(np.concatenate([r[i] for r in rec]).astype(np.int64) for i in range(4))


def _interval_counts(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    d = np.zeros(NUM_CUTOFFS + 1, dtype=np.int64)
    np.add.at(d, lo, 1)
    np.add.at(d, hi, -1)
    return np.cumsum(d)[:NUM_CUTOFFS]


def _sum_ha(p: np.ndarray, p_frame: np.ndarray, lo, hi, ha) -> np.ndarray:
    """Per cutoff, the op's float32 ``sum_ha``: per frame, a sequential sum over the
    TPs in prediction order; then over frames, in frame order."""
    out = np.zeros(NUM_CUTOFFS, dtype=np.float32)
    if p.size == 0:
        return out
    o = np.lexsort((lo, p))
    p, lo, hi, ha = p[o], lo[o], hi[o], ha[o]
    cut = np.arange(NUM_CUTOFFS)
    vals = np.where((cut >= lo[:, None]) & (cut < hi[:, None]), ha[:, None], np.float32(0))
    # one row per prediction (its records cover disjoint cutoff ranges)
    first = np.flatnonzero(np.r_[True, p[1:] != p[:-1]])
    vals = np.maximum.reduceat(vals, first, axis=0)
    up = p[first]
    fr = p_frame[up]
    fstart = np.r_[True, fr[1:] != fr[:-1]]
    frame_row = np.cumsum(fstart) - 1
    rank = np.arange(up.size) - np.flatnonzero(fstart)[frame_row]
    sums = np.zeros((int(frame_row[-1]) + 1, NUM_CUTOFFS), dtype=np.float32)
    for k in range(int(rank.max()) + 1):
        sel = rank == k
        sums[frame_row[sel]] += vals[sel]  # float32, one add per frame and cutoff
    return np.cumsum(sums, axis=0, dtype=np.float32)[-1]


def _shard_ap(present, tp, matched_l1, n_gt_l1, n_gt, sum_ha) -> dict:
    """AP / APH per level from per-cutoff counts of one shard."""
    f32 = np.float32
    out = {}
    fp = present - tp
    for level, fn in (("LEVEL_1", n_gt_l1 - matched_l1), ("LEVEL_2", n_gt - tp)):
        tp_fp = tp + fp
        tp_fn = tp + fn
        with np.errstate(divide="ignore", invalid="ignore"):
            prec = np.where(tp_fp > 0, tp.astype(f32) / tp_fp.astype(f32), f32(0))
            prec_h = np.where(tp_fp > 0, sum_ha / tp_fp.astype(f32), f32(0))
            rec = np.where(tp_fn > 0, tp.astype(f32) / tp_fn.astype(f32), f32(0))
        prec = np.where(rec == 0, f32(1), prec).astype(f32)
        prec_h = np.where(rec == 0, f32(1), prec_h).astype(f32)
        rec = rec.astype(f32)
        out[level] = {"AP": average_precision(prec, rec),
                      "APH": average_precision(prec_h, rec)}
    return out


def evaluate(frames: Union[Sequence[Mapping[str, Any]], str, Path]) -> dict:
    """The official Waymo AP / APH of ``frames`` (a list of frame dicts, or the path
    of a JSON file that :func:`load_frames` reads).

    Returns ``result[class][f"iou_{t}"][level][range] = {"AP": float, "APH": float}``
    for class in :data:`CLASSES` (``iou_0.7`` and ``iou_0.5`` for Vehicle,
    ``iou_0.5`` for the others), level in :data:`LEVELS` and range in
    :data:`RANGES` (``"ALL"`` = the OBJECT_TYPE breakdown). Raises
    :class:`WaymoFormatError` for bad input (see :func:`validate_frame`).
    """
    if isinstance(frames, (str, Path)):
        frames = load_frames(frames)
    flat = _Flat(frames)
    result: dict = {}
    for ci, name in enumerate(CLASSES):
        gi = np.flatnonzero(flat.g_cls == ci)
        pi = np.flatnonzero(flat.p_cls == ci)
        G, P = flat.g_box[gi], flat.p_box[pi]
        g_frame, p_frame = flat.g_frame[gi], flat.p_frame[pi]
        g_level, g_bucket = flat.g_level[gi], flat.g_bucket[gi]
        p_k, p_bucket = flat.p_k[pi], flat.p_bucket[pi]
        ep, eg, eiou = _candidate_ious(P, G, p_frame, g_frame, flat.num_frames)
        weight = np.floor((eiou * np.float32(_MAX_IOU)).astype(np.float64) + 0.5)
        ha_all = heading_accuracy(P[ep, 6], G[eg, 6])
        result[name] = {}
        for t in IOU_THRESHOLDS[name]:
            ok = eiou >= np.float32(t)
            table: dict = {level: {} for level in LEVELS}
            for gen in ("ALL", "RANGE"):
                sel = ok if gen == "ALL" else ok & (p_bucket[ep] == g_bucket[eg])
                e_idx = np.flatnonzero(sel)
                p_grp = p_frame * 4 + (0 if gen == "ALL" else 1 + p_bucket)
                g_grp = g_frame * 4 + (0 if gen == "ALL" else 1 + g_bucket)
                rp, rg, lo, hi = _match_records(p_k, p_grp, g_grp, ep[e_idx], eg[e_idx],
                                                weight[e_idx].astype(np.int64))
                # the HA of each record's pair: look the pair up among the edges
                key_e = ep[e_idx] * max(G.shape[0], 1) + eg[e_idx]
                key_r = rp * max(G.shape[0], 1) + rg
                oe = np.argsort(key_e)
                rha = ha_all[e_idx][oe][np.searchsorted(key_e[oe], key_r)] if rp.size else \
                    np.zeros(0, np.float32)
                shards = [(RANGES[0], None)] if gen == "ALL" else \
                    [(RANGES[1 + b], b) for b in range(3)]
                for rname, b in shards:
                    pm = np.ones(P.shape[0], bool) if b is None else p_bucket == b
                    gm = np.ones(G.shape[0], bool) if b is None else g_bucket == b
                    rm = np.ones(rp.size, bool) if b is None else p_bucket[rp] == b
                    cnt = np.bincount(p_k[pm], minlength=NUM_CUTOFFS + 1)
                    present = np.cumsum(cnt[::-1])[::-1][1:]  # #{k > i}
                    tp = _interval_counts(lo[rm], hi[rm])
                    l1 = rm & (g_level[rg] == 1)
                    matched_l1 = _interval_counts(lo[l1], hi[l1])
                    sum_ha = _sum_ha(rp[rm], p_frame, lo[rm], hi[rm], rha[rm])
                    aps = _shard_ap(present, tp, matched_l1, int(np.sum(gm & (g_level == 1))),
                                    int(gm.sum()), sum_ha)
                    for level in LEVELS:
                        table[level][rname] = aps[level]
            result[name][f"iou_{t}"] = {lv: {r: table[lv][r] for r in RANGES} for lv in LEVELS}
    return result


# ----------------------------------------------------------------------------- output
def format_table(result: Mapping[str, Any]) -> str:
    """The paper's Table 2 layout: per class and IoU, 3D mAP / mAPH (x100) for
    Overall, 0-30 m, 30-50 m, 50 m-inf, at LEVEL_1 and LEVEL_2."""
    heads = ("Overall", "0-30m", "30-50m", "50m-inf")
    lines = []
    for name in CLASSES:
        for key in sorted(result.get(name, {}), key=lambda k: -float(k[4:])):
            lines.append(f"{name} (IoU = {key[4:]})")
            lines.append(f"{'':10s}" + "".join(f"{h:>17s}" for h in heads))
            lines.append(f"{'':10s}" + f"{'mAP / mAPH':>17s}" * len(heads))
            for level in LEVELS:
                row = result[name][key][level]
                cells = "".join(f"{100 * row[r]['AP']:>9.2f} /{100 * row[r]['APH']:>6.2f}"
                                for r in RANGES)
                lines.append(f"{level:10s}{cells}")
            lines.append("")
    return "\n".join(lines)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("frames", metavar="FRAMES.json",
                        help="frames with GT and predictions ({'frames': [...]}, "
                             ".json or .json.gz)")
    parser.add_argument("--json", default=None, metavar="OUT.json",
                        help="also write the nested AP / APH dict as JSON")


def run_cli(args: argparse.Namespace) -> int:
    try:
        result = evaluate(load_frames(args.frames))
    except WaymoFormatError as exc:
        print(f"eval-waymo: error: {exc}", file=sys.stderr)
        return 1
    sys.stdout.write(format_table(result))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(result, f, indent=2)
            f.write("\n")
    return 0
