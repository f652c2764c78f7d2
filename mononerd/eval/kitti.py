"""The official KITTI 3D object evaluation, re-implemented for the CPU (NumPy only).

Protocol (what the benchmark's devkit computes; written from its description)
----------------------------------------------------------------------------
For each class c, difficulty d (easy / moderate / hard) and metric m
(``bbox`` = 2D IoU, ``bev`` = rotated IoU in the camera x-z plane, ``3d`` =
BEV intersection x vertical overlap), with minimum overlap ``theta[m, c]``:

1. *Ignore flags.* A ground-truth (GT) object is **valid** (0) when its name is
   c and it passes difficulty d: occlusion <= (0, 1, 2)[d], truncation <=
   (0.15, 0.3, 0.5)[d] and 2D height > (40, 25, 25)[d] px. It is **ignored** (1)
   when it is c but fails d, or is a neighbouring class (Van for Car,
   Person_sitting for Pedestrian); any other GT is **skipped** (-1). A detection
   is ignored (1) when its 2D height < (40, 25, 25)[d] (whatever its class),
   else valid (0) when its class is c, else skipped (-1). ``DontCare`` GT boxes
   are kept as 2D regions.
2. *Matching*, per frame, greedily over the GT in file order, among detections
   not yet assigned whose overlap is strictly above theta: to collect score
   thresholds, the highest-scoring detection is taken; at a score threshold t
   (detections with score < t removed) the valid detection with the largest
   overlap is taken, else the first ignored one. A match of a valid GT with a
   valid detection is a true positive (TP); a match involving an ignored GT or
   detection is neither TP nor FP; an unmatched valid GT is a false negative;
   an unassigned valid detection above t is a false positive (FP) unless (bbox
   metric only) it overlaps a DontCare region by more than theta, the overlap
   being intersection / detection area.
3. *Thresholds*: the scores of the TPs of the threshold pass, sorted
   decreasingly, sampled at recall steps of 1/40 (41 points; the devkit's
   "closest recall" rule, :func:`thresholds_from_scores`).
4. *Precision* at threshold k: TP / (TP + FP), made monotone by a running max
   from the right. AP_R40 = 100 * mean of points 1..40 (point 0 skipped);
   AP_R11 = 100 * mean of points 0, 4, ..., 40. AOS replaces TP by
   sum (1 + cos(alpha_gt - alpha_det)) / 2 over the TPs (bbox matching).

Overlap blocks: ``strict`` (Car 0.7/0.7/0.7, Pedestrian and Cyclist 0.5/0.5/0.5
for bbox/bev/3d) and ``loose`` (Car 0.7/0.5/0.5, Pedestrian and Cyclist
0.5/0.25/0.25), reported under ``"Car"`` and ``"Car@loose"``.

Implementation: all frames are evaluated at once. Overlaps are computed for
the object pairs of each frame (rotated IoU from :mod:`mononerd.geometry`, in
float64: identical boxes have IoU exactly 1). The greedy matching, which is
sequential only over the GT of a frame, runs as one vectorised step per GT
position, for all frames and all 41 thresholds together.

Deviations from the devkit code: a precision of 0 / 0 (no TP and no FP at a
threshold, only possible when every detection above it is ignored) counts as 0
where the devkit gives nan; overlaps are float64 where its rotated IoU is
float32 (it also misses some exact cases such as identical boxes); AOS is always
computed (the devkit skips it when the detections' alpha is -10, i.e. unknown).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from mononerd.cli import reports_errors
from mononerd.data.kitti_format import (
    KITTI_CLASSES,
    MAX_OCCLUSION,
    MAX_TRUNCATION,
    MIN_HEIGHT,
    KittiFormatError,
    empty_anno,
    read_label_file,
    read_split_file,
)
from mononerd.geometry import cam_overlaps_paired, iou_2d_paired

__all__ = [
    "DEFAULT_CLASSES",
    "DIFFICULTIES",
    "MIN_OVERLAPS",
    "ap_r11",
    "ap_r40",
    "configure_parser",
    "evaluate",
    "evaluate_dirs",
    "format_results",
    "load_annos",
    "run_cli",
    "thresholds_from_scores",
]

DEFAULT_CLASSES = KITTI_CLASSES
DIFFICULTIES = ("easy", "moderate", "hard")
METRICS = ("bbox", "bev", "3d")
N_SAMPLE_PTS = 41
# class -> (strict (bbox, bev, 3d), loose (bbox, bev, 3d))
MIN_OVERLAPS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "Car": ((0.7, 0.7, 0.7), (0.7, 0.5, 0.5)),
    "Pedestrian": ((0.5, 0.5, 0.5), (0.5, 0.25, 0.25)),
    "Cyclist": ((0.5, 0.5, 0.5), (0.5, 0.25, 0.25)),
    "Van": ((0.7, 0.7, 0.7), (0.7, 0.5, 0.5)),
    "Person_sitting": ((0.5, 0.5, 0.5), (0.5, 0.25, 0.25)),
    "Truck": ((0.7, 0.7, 0.7), (0.7, 0.5, 0.5)),
}
BLOCK_SUFFIX = ("", "@loose")
# lower-case class -> its neighbouring class (neither TP nor FP)
NEIGHBOURS = {"car": "van", "pedestrian": "person_sitting"}


# ---------------------------------------------------------------------------
# stacked objects and overlaps
# ---------------------------------------------------------------------------
@dataclass
class _Objects:
    """The objects of all frames, concatenated; frame f owns ``offsets[f]:offsets[f+1]``."""

    offsets: np.ndarray  # [F + 1]
    name: np.ndarray  # [N] lower-case names
    is_dontcare: np.ndarray  # [N] name == "DontCare" (case-sensitive, as the devkit)
    bbox: np.ndarray  # [N, 4]
    alpha: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    boxes: np.ndarray  # [N, 7] camera boxes (x, y, z, h, w, l, ry)
    score: np.ndarray

    @property
    def height(self) -> np.ndarray:
        return self.bbox[:, 3] - self.bbox[:, 1]


def _stack(annos: Sequence[dict], what: str) -> _Objects:
    counts = np.array([len(a["name"]) for a in annos], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    for i, a in enumerate(annos):
        for key in ("bbox", "location", "dimensions"):
            arr = np.asarray(a[key])
            if arr.shape != (counts[i], 4 if key == "bbox" else 3):
                raise ValueError(
                    f"{what}[{i}][{key!r}] has shape {arr.shape}, expected ({counts[i]}, ...)"
                )

    def cat(key, shape_tail=(), dtype=np.float64, default=None):
        parts = []
        for a, n in zip(annos, counts):
            v = a.get(key, default)
            v = np.zeros((n,) + shape_tail) if v is None else np.asarray(v, dtype=dtype)
            parts.append(v.reshape((n,) + shape_tail))
        return np.concatenate(parts) if parts else np.zeros((0,) + shape_tail, dtype=dtype)

    names = np.concatenate([np.asarray(a["name"], dtype=str) for a in annos] or [np.zeros(0, str)])
    dims = cat("dimensions", (3,))  # (h, w, l)
    loc = cat("location", (3,))
    ry = cat("rotation_y")
    boxes = np.concatenate([loc, dims, ry[:, None]], axis=1)
    return _Objects(
        offsets=offsets,
        name=np.char.lower(names.astype(str)),
        is_dontcare=names == "DontCare",
        bbox=cat("bbox", (4,)),
        alpha=cat("alpha"),
        truncated=cat("truncated"),
        occluded=cat("occluded"),
        boxes=boxes,
        score=cat("score", default=None),
    )


def _frame_pairs(a_off: np.ndarray, b_off: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (a, b) index pairs of objects in the same frame, a-major."""
    na, nb = np.diff(a_off), np.diff(b_off)
    a_frame = np.repeat(np.arange(na.size), na)
    reps = nb[a_frame]
    pa = np.repeat(np.arange(a_frame.size), reps)
    starts = np.cumsum(reps) - reps
    within = np.arange(int(reps.sum())) - np.repeat(starts, reps)
    pb = np.repeat(b_off[:-1][a_frame], reps) + within
    return pa, pb


@dataclass
class _Pairs:
    gt: np.ndarray
    det: np.ndarray
    overlap: np.ndarray


@dataclass
class _Overlaps:
    metric: dict[str, _Pairs]  # only pairs with overlap > 0
    dontcare: np.ndarray  # [D] max over the frame's DontCare regions of I / |det|


def _compute_overlaps(gt: _Objects, dt: _Objects) -> _Overlaps:
    pg, pd = _frame_pairs(gt.offsets, dt.offsets)
    out: dict[str, _Pairs] = {}
    ov = iou_2d_paired(gt.bbox[pg], dt.bbox[pd])
    keep = ov > 0
    out["bbox"] = _Pairs(pg[keep], pd[keep], ov[keep])
    bev, d3 = cam_overlaps_paired(gt.boxes[pg], dt.boxes[pd])
    for name, ov in (("bev", bev), ("3d", d3)):
        keep = ov > 0
        out[name] = _Pairs(pg[keep], pd[keep], ov[keep])

    dc_max = np.zeros(dt.score.size)
    dc_idx = np.flatnonzero(gt.is_dontcare)
    if dc_idx.size:
        dc_counts = np.bincount(_frame_of(gt.offsets)[dc_idx], minlength=gt.offsets.size - 1)
        dc_off = np.concatenate([[0], np.cumsum(dc_counts)])
        qd, qc = _frame_pairs(dt.offsets, dc_off)
        if qd.size:
            frac = iou_2d_paired(dt.bbox[qd], gt.bbox[dc_idx[qc]], criterion="a")
            starts = np.flatnonzero(np.r_[True, qd[1:] != qd[:-1]])
            dc_max[qd[starts]] = np.maximum.reduceat(frac, starts)
    return _Overlaps(out, dc_max)


def _frame_of(offsets: np.ndarray) -> np.ndarray:
    return np.repeat(np.arange(offsets.size - 1), np.diff(offsets))


# ---------------------------------------------------------------------------
# protocol pieces
# ---------------------------------------------------------------------------
def _ignore_flags(gt: _Objects, dt: _Objects, cls: str, difficulty: int):
    """(ignored_gt [G], ignored_det [D], number of valid GT) for a class and difficulty."""
    c = cls.lower()
    neighbour = NEIGHBOURS.get(c)
    is_cls = gt.name == c
    is_neigh = (gt.name == neighbour) if neighbour is not None else np.zeros_like(is_cls)
    hard = (
        (gt.occluded > MAX_OCCLUSION[difficulty])
        | (gt.truncated > MAX_TRUNCATION[difficulty])
        | (gt.height <= MIN_HEIGHT[difficulty])
    )
    ig_gt = np.full(gt.name.size, -1, dtype=np.int8)
    ig_gt[is_neigh | (is_cls & hard)] = 1
    ig_gt[is_cls & ~hard] = 0
    ig_dt = np.full(dt.name.size, -1, dtype=np.int8)
    ig_dt[dt.name == c] = 0
    ig_dt[np.abs(dt.bbox[:, 3] - dt.bbox[:, 1]) < MIN_HEIGHT[difficulty]] = 1
    return ig_gt, ig_dt, int(np.count_nonzero(ig_gt == 0))


def thresholds_from_scores(
    scores: np.ndarray, num_gt: int, num_points: int = N_SAMPLE_PTS
) -> np.ndarray:
    """Score thresholds sampling the recall axis (the devkit's rule, same float arithmetic).

    Scores are visited in decreasing order with a recall target r (starting at 0,
    raised by 1/(num_points-1) at every kept threshold): score i (recall
    (i+1)/num_gt) is kept unless the next score's recall (i+2)/num_gt is closer
    to r, i.e. unless ``(i+2)/n - r < r - (i+1)/n``; the last score is always kept.
    """
    s = np.sort(np.asarray(scores, dtype=np.float64))[::-1]
    n = s.size
    if n == 0:
        return s
    i = np.arange(n)
    left = (i + 1) / num_gt
    right = np.where(i < n - 1, (i + 2) / num_gt, left)
    not_last = i < n - 1
    out, current, start = [], 0.0, 0
    step = 1 / (num_points - 1.0)
    while start < n:
        skip = ((right[start:] - current) < (current - left[start:])) & not_last[start:]
        k = start + int(np.argmin(skip))  # first kept index (the last one is never skipped)
        out.append(s[k])
        current += step
        start = k + 1
    return np.asarray(out)


def _greedy(step, gt, det, keys, available, num_t: int) -> np.ndarray:
    """Greedy matching of candidate pairs, for ``num_t`` thresholds at once.

    ``step[p]``: position of the pair's GT in its frame (GT are matched in this
    order; one GT per frame per position, so a position is one vectorised step);
    ``keys``: lexsort keys (least significant first) ranking a GT's candidates,
    best first; ``available [P, T]`` (or None): the detection passes threshold t.
    Returns ``chosen [P, T]``: pair p is its GT's match at threshold t.
    """
    P = gt.size
    chosen = np.zeros((P, num_t), dtype=bool)
    if P == 0:
        return chosen
    order = np.lexsort(tuple(keys) + (gt, step))
    det_ids, det_c = np.unique(det, return_inverse=True)
    assigned = np.zeros((det_ids.size, num_t), dtype=bool)
    s_sorted = step[order]
    bounds = np.flatnonzero(s_sorted[1:] != s_sorted[:-1]) + 1
    starts = np.concatenate([[0], bounds])
    ends = np.concatenate([bounds, [P]])
    for a, b in zip(starts.tolist(), ends.tolist()):
        idx = order[a:b]
        dc = det_c[idx]
        free = ~assigned[dc]
        if available is not None:
            free &= available[idx]
        n = b - a
        g = gt[idx]
        seg = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
        pos = np.where(free, np.arange(n)[:, None], n)
        first = np.minimum.reduceat(pos, seg, axis=0)  # [n_gt, T]
        gi, ti = np.nonzero(first < n)
        p = first[gi, ti]
        chosen[idx[p], ti] = True
        assigned[dc[p], ti] = True
    return chosen


def _curves(
    gt: _Objects,
    dt: _Objects,
    pairs: _Pairs,
    ig_gt: np.ndarray,
    ig_dt: np.ndarray,
    num_valid: int,
    theta: float,
    dontcare: Optional[np.ndarray],
    gt_step: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Monotone precision and AOS curves ``[41]`` for one class/difficulty/metric/overlap."""
    prec = np.zeros(N_SAMPLE_PTS)
    aos = np.zeros(N_SAMPLE_PTS)
    keep = (pairs.overlap > theta) & (ig_gt[pairs.gt] != -1) & (ig_dt[pairs.det] != -1)
    g, d, ov = pairs.gt[keep], pairs.det[keep], pairs.overlap[keep]
    step = gt_step[g]
    score = dt.score[d]
    valid_pair = (ig_gt[g] == 0) & (ig_dt[d] == 0)

    # pass 1: highest score first (ties: first detection); TP scores give the thresholds
    first = _greedy(step, g, d, (d, -score), None, 1)[:, 0]
    thresholds = thresholds_from_scores(score[first & valid_pair], num_valid)
    T = thresholds.size
    if T == 0:
        return prec, aos

    # pass 2: valid detections by overlap (ties: first), then ignored ones by index
    cat = ig_dt[d]
    chosen = _greedy(
        step, g, d, (d, np.where(cat == 0, -ov, 0.0), cat), score[:, None] >= thresholds, T
    )
    tp_pairs = chosen & valid_pair[:, None]
    tp = tp_pairs.sum(axis=0)
    similarity = (1.0 + np.cos(gt.alpha[g] - dt.alpha[d])) / 2.0
    sim = (tp_pairs * similarity[:, None]).sum(axis=0)

    counted = ig_dt == 0  # detections that can be FP
    if dontcare is not None:
        counted = counted & ~(dontcare > theta)
    counted_scores = np.sort(dt.score[counted])
    n_above = counted_scores.size - np.searchsorted(counted_scores, thresholds, side="left")
    assigned_counted = (chosen & counted[d][:, None]).sum(axis=0)
    fp = n_above - assigned_counted

    denom = (tp + fp).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        prec[:T] = np.where(denom > 0, tp / denom, 0.0)
        aos[:T] = np.where(denom > 0, sim / denom, 0.0)
    prec = np.maximum.accumulate(prec[::-1])[::-1]
    aos = np.maximum.accumulate(aos[::-1])[::-1]
    return prec, aos


def ap_r40(precision: np.ndarray) -> float:
    """100 * mean of precision points 1..40 (summed in order, as the devkit)."""
    total = 0.0
    for i in range(1, N_SAMPLE_PTS):
        total = total + float(precision[i])
    return total / 40 * 100


def ap_r11(precision: np.ndarray) -> float:
    """100 * mean of precision points 0, 4, ..., 40."""
    total = 0.0
    for i in range(0, N_SAMPLE_PTS, 4):
        total = total + float(precision[i])
    return total / 11 * 100


def _canonical_class(cls: str) -> str:
    for known in MIN_OVERLAPS:
        if known.lower() == cls.strip().lower():
            return known
    raise ValueError(f"unknown class {cls!r}; known: {', '.join(MIN_OVERLAPS)}")


# ---------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------
def evaluate(
    gt_annos: Sequence[dict], dt_annos: Sequence[dict], classes: Sequence[str] = DEFAULT_CLASSES
) -> dict[str, dict]:
    """Evaluate detections against ground truth with the official KITTI protocol.

    ``gt_annos``, ``dt_annos``: one annotation dict per frame, in the same order
    (see :mod:`mononerd.data.kitti_format`: ``name``, ``truncated``,
    ``occluded``, ``alpha``, ``bbox``, ``dimensions`` (h, w, l), ``location``,
    ``rotation_y`` and, for detections, ``score``).

    Returns ``{cls: {metric: {"R40": {"easy", "moderate", "hard"}, "R11": {...}}}}``
    with metrics ``3d``, ``bev``, ``bbox``, ``aos`` (AP in percent) for the
    strict overlaps under ``cls`` and for the loose ones under ``cls + "@loose"``.
    """
    if len(gt_annos) != len(dt_annos):
        raise ValueError(
            f"{len(gt_annos)} ground-truth frames but {len(dt_annos)} detection frames"
        )
    classes = [_canonical_class(c) for c in classes]
    gt = _stack(gt_annos, "gt_annos")
    dt = _stack(dt_annos, "dt_annos")
    overlaps = _compute_overlaps(gt, dt)
    gt_step = np.arange(gt.name.size) - np.repeat(gt.offsets[:-1], np.diff(gt.offsets))

    results: dict[str, dict] = {}
    cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
    for cls in classes:
        flags = [_ignore_flags(gt, dt, cls, d) for d in range(3)]
        for block, suffix in enumerate(BLOCK_SUFFIX):
            table: dict[str, dict] = {
                m: {"R40": {}, "R11": {}} for m in ("3d", "bev", "bbox", "aos")
            }
            for m_idx, metric in enumerate(METRICS):
                theta = MIN_OVERLAPS[cls][block][m_idx]
                for d, diff in enumerate(DIFFICULTIES):
                    key = (cls, metric, d, theta)
                    if key not in cache:
                        ig_gt, ig_dt, num_valid = flags[d]
                        dc = overlaps.dontcare if metric == "bbox" else None
                        cache[key] = _curves(
                            gt,
                            dt,
                            overlaps.metric[metric],
                            ig_gt,
                            ig_dt,
                            num_valid,
                            theta,
                            dc,
                            gt_step,
                        )
                    prec, aos = cache[key]
                    table[metric]["R40"][diff] = ap_r40(prec)
                    table[metric]["R11"][diff] = ap_r11(prec)
                    if metric == "bbox":
                        table["aos"]["R40"][diff] = ap_r40(aos)
                        table["aos"]["R11"][diff] = ap_r11(aos)
            results[cls + suffix] = table
    return results


def load_annos(
    directory: str | os.PathLike, ids: Sequence[str], missing_ok: bool = False,
    require_score: bool = False,
) -> list[dict]:
    """Read ``directory/ID.txt`` for each id; a missing file raises
    :class:`KittiFormatError` unless ``missing_ok`` (then the frame is empty).
    ``require_score``: every line needs its score (detection files); a non-finite
    value (inf, NaN) anywhere raises naming the file and line."""
    out = []
    directory = Path(directory)
    for fid in ids:
        path = directory / f"{fid}.txt"
        if missing_ok and not path.exists():
            out.append(empty_anno())
        else:
            out.append(read_label_file(path, require_score))
    return out


def evaluate_dirs(
    label_dir: str | os.PathLike,
    det_dir: str | os.PathLike,
    split_file: Optional[str | os.PathLike] = None,
    classes: Sequence[str] = DEFAULT_CLASSES,
) -> dict[str, dict]:
    """:func:`evaluate` on KITTI label files.

    Frames: the ids of ``split_file`` (one a line), else every ``*.txt`` in
    ``label_dir``. Each frame needs ``label_dir/ID.txt`` (a missing one raises,
    naming the split-file line); a frame without ``det_dir/ID.txt`` has no
    detections (with a warning giving their count and first ids), but a
    ``det_dir`` holding none of the frames' files raises :class:`KittiFormatError`
    naming it (and its ``data/`` subfolder when that holds them).
    """
    label_dir, det_dir = Path(label_dir), Path(det_dir)
    if not label_dir.is_dir():
        raise KittiFormatError(label_dir, "label directory not found")
    if not det_dir.is_dir():
        raise KittiFormatError(det_dir, "detection directory not found")
    if split_file is not None:
        entries = read_split_file(split_file)
        for fid, line in entries:
            if not (label_dir / f"{fid}.txt").is_file():
                raise KittiFormatError(
                    split_file,
                    f"frame {fid!r} has no label file {label_dir / (fid + '.txt')}",
                    line,
                )
        ids = [fid for fid, _ in entries]
    else:
        ids = sorted(p.stem for p in label_dir.glob("*.txt"))
    if not ids:
        raise KittiFormatError(split_file or label_dir, "no frames to evaluate")
    gt_annos = load_annos(label_dir, ids)
    _check_detection_files(det_dir, ids)
    dt_annos = load_annos(det_dir, ids, missing_ok=True, require_score=True)
    return evaluate(gt_annos, dt_annos, classes)


def _check_detection_files(det_dir: Path, ids: Sequence[str]) -> None:
    """A detection folder holding none of the frames' files is an error (most likely
    the wrong folder: it would score all-zero APs); some missing files warn."""
    present = {p.name for p in det_dir.iterdir()} if det_dir.is_dir() else set()
    missing = [fid for fid in ids if f"{fid}.txt" not in present]
    if not missing:
        return
    if len(missing) == len(ids):
        hint = ""
        sub = det_dir / "data"
        if sub.is_dir() and any((sub / f"{fid}.txt").is_file() for fid in ids[:100]):
            hint = f"; the detections seem to be in its data/ subfolder: {sub}"
        raise KittiFormatError(
            det_dir,
            f"detection folder holds none of the {len(ids)} frames' files "
            f"(e.g. {ids[0]}.txt){hint}",
        )
    import warnings

    first = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
    warnings.warn(
        f"{det_dir}: {len(missing)} of {len(ids)} frames have no detection file "
        f"(counted as frames without detections): {first}",
        stacklevel=3,
    )


def format_results(results: dict[str, dict]) -> str:
    """The official-style table: per class and overlap block, AP_R11 then AP_R40
    rows for bbox, bev, 3d and aos over easy, moderate, hard."""
    lines = []
    for key, table in results.items():
        cls, _, loose = key.partition("@")
        block = 1 if loose else 0
        th = MIN_OVERLAPS[cls][block]
        for label, rule in (("AP", "R11"), ("AP_R40", "R40")):
            lines.append(f"{cls} {label}@{th[0]:.2f}, {th[1]:.2f}, {th[2]:.2f}:")
            for metric, name in (
                ("bbox", "bbox"),
                ("bev", "bev "),
                ("3d", "3d  "),
                ("aos", "aos "),
            ):
                vals = [table[metric][rule][d] for d in DIFFICULTIES]
                lines.append(f"{name} AP:" + ", ".join(f"{v:.4f}" for v in vals))
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# command line: mononerd eval-kitti
# ---------------------------------------------------------------------------
def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--label-dir", required=True, help="ground-truth label_2 directory")
    parser.add_argument(
        "--det-dir", required=True, help="detections, one KITTI label file per frame"
    )
    parser.add_argument(
        "--split-file", default=None, help="frame ids to evaluate (default: all labels)"
    )
    parser.add_argument(
        "--classes",
        default=",".join(DEFAULT_CLASSES),
        help="comma-separated (default: %(default)s)",
    )
    parser.add_argument("--json", default=None, metavar="OUT.json", help="write the APs as JSON")


@reports_errors("eval-kitti")
def run_cli(args: argparse.Namespace) -> int:
    from mononerd.fileio import atomic_write, output_dir

    classes = [c for c in args.classes.split(",") if c.strip()]
    if args.json:  # before the evaluation: a path that cannot be written fails at once
        output_dir(Path(args.json).parent, f"--json {args.json}: folder")
        if Path(args.json).is_dir():
            raise ValueError(f"--json {args.json}: is a folder, not a file")
    results = evaluate_dirs(args.label_dir, args.det_dir, args.split_file, classes)
    sys.stdout.write(format_results(results))
    if args.json:
        atomic_write(args.json, json.dumps(results, indent=2) + "\n")
    return 0
