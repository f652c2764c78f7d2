"""The Waymo metrics: generated val-sized frames, the official op side by side, a benchmark row.

- :func:`make_waymo_frames`: random but plausible front-camera frames (the input
  layout of :func:`mononerd.eval.waymo.evaluate`), with misses, false positives,
  duplicates, class confusions, heading flips, boxes near 30 m and 50 m, scores
  on the 0.01 cutoffs; ``edge_cases=True`` adds tiny boxes, scores outside
  [0, 1], un-normalised headings, GT without points or labelled LEVEL_2.
- :func:`official_evaluate`: the same nested dict from the official op
  (``waymo_open_dataset`` ``py_metrics_ops.detection_metrics``, configured as
  OpenPCDet's ``waymo_eval.py`` does, plus the RANGE breakdown), where the
  package is installed.
- :func:`compare`: both on many generated sets; ``python -m
  mononerd.benchmarks.eval_waymo --sets 50`` prints the largest difference.
- :func:`rows`: the ``mononerd bench`` row (40,000 frames, the size of the
  paper's val set; ours and, where it imports, the op).
"""

from __future__ import annotations

import argparse
import time
from typing import Any, Optional

import numpy as np

from mononerd.benchmarks import Row
from mononerd.eval.waymo import (
    CLASSES,
    IOU_THRESHOLDS,
    LEVELS,
    RANGES,
    evaluate,
    gt_difficulty_levels,
)

_WAYMO_TYPE = {"Vehicle": 1, "Pedestrian": 2, "Cyclist": 4}
_SIZES = {"Vehicle": (4.6, 2.0, 1.7), "Pedestrian": (0.9, 0.85, 1.75),
          "Cyclist": (1.8, 0.8, 1.75)}


def make_waymo_frames(num_frames: int, seed: int = 0, gt_per_frame: float = 6.0,
                      fp_per_frame: float = 4.0, edge_cases: bool = False) -> list:
    """``num_frames`` random frames (vehicle frame: x forward, y left, z up).

    Per frame ~``gt_per_frame`` GT (70 % Vehicle, 22 % Pedestrian, 8 % Cyclist)
    in the front camera's field of view up to 80 m, LiDAR point counts falling
    with distance; 80 % of the GT detected with noise growing with distance
    (5 % of them with the heading flipped, 10 % with a duplicate, 4 % with the
    wrong class), scores higher for better boxes, 10 % of them rounded to the
    0.01 grid; ~``fp_per_frame`` false positives. Deterministic in ``seed``.
    """
    rng = np.random.default_rng(seed)
    frames = []
    names = np.array(CLASSES)
    for f in range(num_frames):
        n = rng.poisson(gt_per_frame)
        cls = names[rng.choice(3, size=n, p=[0.7, 0.22, 0.08])]
        dist = rng.uniform(2.0, 80.0, n)
        if n and rng.random() < 0.2:  # a box right at a range boundary
            dist[0] = rng.choice([30.0, 50.0]) + rng.normal(0, 0.3)
        ang = rng.uniform(-0.9, 0.9, n)
        size = np.array([_SIZES[c] for c in cls]).reshape(n, 3) * rng.normal(1, 0.1, (n, 3))
        gt = np.column_stack([dist * np.cos(ang), dist * np.sin(ang),
                              rng.normal(0.9, 0.3, n), size, rng.uniform(-np.pi, np.pi, n)])
        points = np.maximum(0, (rng.lognormal(4.0, 1.0, n) * (20.0 / dist) ** 1.5)).astype(int)
        diff = np.where(rng.random(n) < 0.05, 2, 0)
        pb, ps, pc = [], [], []
        for i in range(n):
            if rng.random() > 0.8:
                continue
            sigma = 0.05 + 0.006 * dist[i]
            box = gt[i].copy()
            box[:3] += rng.normal(0, sigma, 3) * [1.0, 1.0, 0.5]
            box[3:6] *= rng.normal(1, 0.06, 3)
            box[6] += rng.normal(0, 0.08) + (np.pi if rng.random() < 0.05 else 0.0)
            err = np.linalg.norm(box[:2] - gt[i, :2]) / max(sigma, 1e-3)
            score = float(np.clip(rng.normal(0.85 - 0.12 * err, 0.15), 0.0, 1.0))
            c = cls[i] if rng.random() > 0.04 else names[rng.integers(3)]
            pb.append(box)
            ps.append(score)
            pc.append(c)
            if rng.random() < 0.1:  # a duplicate, usually lower scored
                dup = box.copy()
                dup[:3] += rng.normal(0, 0.15, 3)
                dup[6] += rng.normal(0, 0.3)
                pb.append(dup)
                ps.append(float(np.clip(score - rng.uniform(-0.1, 0.5), 0.0, 1.0)))
                pc.append(c)
        for _ in range(rng.poisson(fp_per_frame)):
            c = names[rng.choice(3, p=[0.7, 0.22, 0.08])]
            d, a = rng.uniform(2.0, 80.0), rng.uniform(-0.9, 0.9)
            pb.append([d * np.cos(a), d * np.sin(a), rng.normal(0.9, 0.3),
                       *(np.array(_SIZES[c]) * rng.normal(1, 0.1, 3)), rng.uniform(-np.pi, np.pi)])
            ps.append(float(rng.uniform(0.0, 0.6)))
            pc.append(c)
        ps = np.asarray(ps, dtype=np.float64)
        grid = rng.random(ps.size) < 0.1
        ps[grid] = np.round(ps[grid], 2)
        pb = np.asarray(pb, dtype=np.float64).reshape(-1, 7)
        if edge_cases and pb.shape[0]:
            k = pb.shape[0]
            tiny = rng.random(k) < 0.02
            pb[tiny, 3 + rng.integers(3)] = rng.choice([0.01, 0.005, 0.0101])
            odd = rng.random(k) < 0.03
            ps[odd] = rng.choice([-0.1, 1.5, 1.0, 0.0], size=int(odd.sum()))
            wrap = rng.random(k) < 0.1
            pb[wrap, 6] += 2 * np.pi * rng.choice([-2, -1, 1, 2], size=int(wrap.sum()))
        if edge_cases and n:
            points[rng.random(n) < 0.05] = 0
            diff[rng.random(n) < 0.05] = 1
        frame: dict[str, Any] = {"frame_id": f"gen_{seed}_{f:06d}"}
        if n:
            frame.update(gt_boxes=np.round(gt, 4).tolist(), gt_classes=cls.tolist(),
                         gt_num_points=points.tolist(), gt_difficulty=diff.tolist())
        if pb.shape[0]:
            frame.update(pred_boxes=np.round(pb, 4).tolist(), pred_scores=ps.tolist(),
                         pred_classes=list(pc))
        frames.append(frame)
    return frames


def make_crowded_frames(num_frames: int, seed: int = 0, copies: float = 0.3) -> list:
    """``num_frames`` crowded frames with exact copies: the case where the assignment
    has ties that the solver's order of operations decides.

    Per frame 0-24 GT (40 % Vehicle, 45 % Pedestrian, 15 % Cyclist) around one
    point (sigma 2 m, so boxes overlap), 0-3 jittered predictions per GT (20 %
    with the heading flipped, 10 % of another class), of which a fraction
    ``copies`` are exact copies of the prediction before them (half of these
    with the heading turned by pi); GT point counts 0-29, difficulty labels 0,
    1, 2; scores uniform, half of them on the 0.01 grid. Deterministic in
    ``seed``.
    """
    rng = np.random.default_rng(seed)
    names = np.array(CLASSES)
    frames = []
    for f in range(num_frames):
        n = int(rng.integers(0, 25))
        cls = names[rng.choice(3, size=n, p=[0.4, 0.45, 0.15])]
        centre = rng.uniform([5.0, -10.0], [60.0, 10.0])
        size = np.array([_SIZES[c] for c in cls]).reshape(n, 3) * rng.normal(1, 0.1, (n, 3))
        gt = np.column_stack([centre + rng.normal(0, 2.0, (n, 2)), rng.normal(1.0, 0.2, n),
                              size, rng.uniform(-4.0, 4.0, n)])
        pb, ps, pc = [], [], []
        for i in range(n):
            for _ in range(int(rng.integers(0, 4))):
                if pb and rng.random() < copies:
                    box = np.array(pb[-1])
                    box[6] += np.pi * rng.integers(2)
                else:
                    box = gt[i].copy()
                    box[:3] += rng.normal(0, 0.15, 3)
                    box[3:6] *= rng.normal(1, 0.05, 3)
                    box[6] += rng.normal(0, 0.5) + (np.pi if rng.random() < 0.2 else 0.0)
                pb.append(box)
                pc.append(str(cls[i]) if rng.random() > 0.1 else str(names[rng.integers(3)]))
                s = float(rng.random())
                ps.append(round(s, 2) if rng.random() < 0.5 else s)
        frame: dict[str, Any] = {"frame_id": f"crowd_{seed}_{f:06d}"}
        if n:
            frame.update(gt_boxes=gt.tolist(), gt_classes=cls.tolist(),
                         gt_num_points=rng.integers(0, 30, n).tolist(),
                         gt_difficulty=rng.choice([0, 0, 1, 2], n).tolist())
        if pb:
            frame.update(pred_boxes=np.asarray(pb).tolist(), pred_scores=ps, pred_classes=pc)
        frames.append(frame)
    return frames


def official_available() -> bool:
    """True where ``waymo_open_dataset``'s metric op imports."""
    try:
        from waymo_open_dataset.metrics.ops import py_metrics_ops  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return False
    return True


def _op_inputs(frames: list) -> dict:
    """Flat op inputs as OpenPCDet builds them (frame id = list index; GT with 0
    points dropped, the points rule for difficulty 0)."""
    pb, pt, ps, pf, gb, gt, gf, gd = [], [], [], [], [], [], [], []
    for i, fr in enumerate(frames):
        boxes = np.asarray(fr.get("gt_boxes", []), dtype=np.float64).reshape(-1, 7)
        pts = np.asarray(fr.get("gt_num_points", []), dtype=np.int64)
        diff = np.asarray(fr.get("gt_difficulty", np.zeros(len(pts))), dtype=np.int64)
        keep = pts > 0
        gb.append(boxes[keep])
        gt += [_WAYMO_TYPE[c] for c, k in zip(fr.get("gt_classes", []), keep) if k]
        gf += [i] * int(keep.sum())
        gd.append(gt_difficulty_levels(pts[keep], diff[keep]))
        boxes = np.asarray(fr.get("pred_boxes", []), dtype=np.float64).reshape(-1, 7)
        pb.append(boxes)
        pt += [_WAYMO_TYPE[c] for c in fr.get("pred_classes", [])]
        ps += list(fr.get("pred_scores", []))
        pf += [i] * boxes.shape[0]
    return dict(
        prediction_bbox=np.concatenate(pb).astype(np.float32),
        prediction_type=np.asarray(pt, dtype=np.uint8),
        prediction_score=np.asarray(ps, dtype=np.float32),
        prediction_frame_id=np.asarray(pf, dtype=np.int64),
        prediction_overlap_nlz=np.zeros(len(pt), dtype=bool),
        ground_truth_bbox=np.concatenate(gb).astype(np.float32),
        ground_truth_type=np.asarray(gt, dtype=np.uint8),
        ground_truth_frame_id=np.asarray(gf, dtype=np.int64),
        ground_truth_difficulty=np.concatenate(gd).astype(np.uint8),
    )


def _op_config(vehicle_iou: float):
    from google.protobuf import text_format
    from waymo_open_dataset.protos import metrics_pb2

    config = metrics_pb2.Config()
    text_format.Merge(f"""
        breakdown_generator_ids: OBJECT_TYPE
        difficulties {{ levels: 1 levels: 2 }}
        breakdown_generator_ids: RANGE
        difficulties {{ levels: 1 levels: 2 }}
        matcher_type: TYPE_HUNGARIAN
        iou_thresholds: 0.0
        iou_thresholds: {vehicle_iou}
        iou_thresholds: 0.5
        iou_thresholds: 0.5
        iou_thresholds: 0.5
        box_type: TYPE_3D
        """, config)
    for x in range(100):  # OpenPCDet's cutoffs
        config.score_cutoffs.append(x * 0.01)
    config.score_cutoffs.append(1.0)
    return config


def official_evaluate(frames: list, inputs: Optional[dict] = None) -> dict:
    """The nested AP / APH dict of :func:`mononerd.eval.waymo.evaluate`, from the
    official op (one run per vehicle IoU threshold; needs ``waymo_open_dataset``)."""
    from waymo_open_dataset.metrics.ops import py_metrics_ops
    from waymo_open_dataset.metrics.python import config_util_py

    inputs = _op_inputs(frames) if inputs is None else inputs
    out: dict = {c: {} for c in CLASSES}
    type_name = {"VEHICLE": "Vehicle", "PEDESTRIAN": "Pedestrian", "CYCLIST": "Cyclist"}
    for t in IOU_THRESHOLDS["Vehicle"]:
        config = _op_config(t)
        res = py_metrics_ops.detection_metrics(config=config.SerializeToString(), **inputs)
        ap, aph = res[0].numpy(), res[1].numpy()
        for name, a, h in zip(config_util_py.get_breakdown_names_from_config(config), ap, aph):
            # OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1, RANGE_TYPE_VEHICLE_[0, 30)_LEVEL_2
            head, level = name[:-8], name[-7:]
            gen, rest = ("OBJECT_TYPE", head[17:]) if head.startswith("OBJECT_TYPE_TYPE_") \
                else ("RANGE", head[11:])
            cls, _, rng = rest.partition("_")
            if cls not in type_name:
                continue
            c = type_name[cls]
            if c != "Vehicle" and t != IOU_THRESHOLDS["Vehicle"][0]:
                continue
            r = "ALL" if gen == "OBJECT_TYPE" else rng
            cell = out[c].setdefault(f"iou_{t if c == 'Vehicle' else 0.5}", {})
            cell.setdefault(level, {})[r] = {"AP": float(a), "APH": float(h)}
    return {c: {k: {lv: {r: out[c][k][lv][r] for r in RANGES} for lv in LEVELS}
                for k in out[c]} for c in CLASSES}


def max_difference(a: dict, b: dict) -> float:
    """Largest |a - b| over all cells of two nested result dicts (same keys)."""
    worst = 0.0
    for c in a:
        for k in a[c]:
            for lv in a[c][k]:
                for r in a[c][k][lv]:
                    for m in ("AP", "APH"):
                        worst = max(worst, abs(a[c][k][lv][r][m] - b[c][k][lv][r][m]))
    return worst


def compare(num_sets: int = 20, frames_per_set: int = 200, seed: int = 1000,
            verbose: bool = True, crowded: Optional[float] = None) -> list:
    """Ours vs the op on ``num_sets`` generated sets, sizes from 1 to
    ``frames_per_set`` frames: :func:`make_waymo_frames` (half of the sets with edge
    cases) or, with ``crowded`` set, :func:`make_crowded_frames` with that fraction
    of exact copies. Returns ``[(seed, frames, max |diff|)]``."""
    out = []
    rng = np.random.default_rng(seed)
    for s in range(num_sets):
        n = int(rng.integers(1, frames_per_set + 1))
        if crowded is None:
            what = f"edge cases {bool(s % 2)}"
            frames = make_waymo_frames(n, seed=seed + s,
                                       gt_per_frame=float(rng.uniform(1, 10)),
                                       fp_per_frame=float(rng.uniform(0, 8)),
                                       edge_cases=bool(s % 2))
        else:
            what = f"crowded, {crowded:.0%} copies"
            frames = make_crowded_frames(n, seed=seed + s, copies=crowded)
        d = max_difference(evaluate(frames), official_evaluate(frames))
        out.append((seed + s, n, d))
        if verbose:
            print(f"set {s}: seed {seed + s}, {n} frames, {what}: "
                  f"max |ours - op| = {d:.3g}", flush=True)
    return out


def eval_waymo_benchmark_row(frames: int = 40000, seed: int = 0,
                             with_official: Optional[bool] = None) -> dict:
    """Time :func:`evaluate` (and the op, where installed) on generated frames.

    Returns ``{"frames", "gt", "predictions", "seconds", "official_seconds"
    (None when not run), "max_difference"}``; the op's time covers both runs it
    needs (vehicle IoU 0.7 and 0.5) and the ``max_difference`` is between the two
    results.
    """
    data = make_waymo_frames(frames, seed=seed)
    t0 = time.perf_counter()
    ours = evaluate(data)
    seconds = time.perf_counter() - t0
    row = {"frames": frames,
           "gt": sum(len(f.get("gt_boxes", [])) for f in data),
           "predictions": sum(len(f.get("pred_boxes", [])) for f in data),
           "seconds": seconds, "official_seconds": None, "max_difference": None}
    if with_official is None:
        with_official = official_available()
    if with_official:
        inputs = _op_inputs(data)
        t0 = time.perf_counter()
        theirs = official_evaluate(data, inputs)
        row["official_seconds"] = time.perf_counter() - t0
        row["max_difference"] = max_difference(ours, theirs)
    return row


def rows(quick: bool = False) -> list[Row]:
    r = eval_waymo_benchmark_row(frames=500 if quick else 40000)
    case = f"{r['frames']} frames, {r['gt']} GT, {r['predictions']} preds"
    vals = {"ours": r["seconds"]}
    if r["official_seconds"] is None:
        note = "official op: waymo_open_dataset not installed here"
    else:
        vals["official op"] = r["official_seconds"]
        note = (f"ours {r['official_seconds'] / r['seconds']:.1f}x faster than the op; "
                f"largest AP/APH difference {r['max_difference']:.2g}")
    note += "; 3 classes (Vehicle at IoU 0.7 and 0.5) x L1/L2 x overall + 3 ranges"
    return [Row("eval_waymo", case, "evaluate", vals, "s", note)]


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(description="compare the Waymo metrics with the official op")
    parser.add_argument("--sets", type=int, default=20)
    parser.add_argument("--frames", type=int, default=200, help="most frames per set")
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--crowded", type=float, default=None, metavar="COPIES",
                        help="crowded frames (make_crowded_frames) with this fraction of "
                             "exact copies among the predictions, e.g. 0.3")
    args = parser.parse_args(argv)
    if not official_available():
        print("waymo_open_dataset is not installed here")
        return 1
    res = compare(args.sets, args.frames, args.seed, crowded=args.crowded)
    print(f"{len(res)} sets, {sum(n for _, n, _ in res)} frames: "
          f"max |ours - op| = {max(d for _, _, d in res):.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
