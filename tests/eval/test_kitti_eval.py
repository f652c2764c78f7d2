"""Tests of the KITTI evaluator (mononerd.eval.kitti).

A literal, loop-per-object reference of the protocol (with shapely overlaps)
checks the vectorised implementation on random data; hand-computed cases check
the protocol itself (thresholds, R40/R11, difficulty, DontCare, neighbours).
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest
from shapely.geometry import Polygon

from mononerd.benchmarks.eval_kitti import eval_kitti_benchmark_row
from mononerd.benchmarks.kitti_annos import make_benchmark_annos, write_annos
from mononerd.data.kitti_format import KittiFormatError, anno_from_objects, write_label_file
from mononerd.eval import kitti as K
from mononerd.geometry import box_corners_cam, iou_2d_paired

# ---------------------------------------------------------------------------
# reference implementation (slow, literal)
# ---------------------------------------------------------------------------


def _ref_iou(metric, g, d):
    """Overlap of one GT and one detection (dicts of scalars) with shapely."""
    if metric == "bbox":
        a, b = g["bbox"], d["bbox"]
        iw = min(a[2], b[2]) - max(a[0], b[0])
        ih = min(a[3], b[3]) - max(a[1], b[1])
        if iw <= 0 or ih <= 0:
            return 0.0
        inter = iw * ih
        ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
        return inter / ua

    def poly(o):
        box = np.r_[o["location"], o["dimensions"], o["rotation_y"]]
        c = box_corners_cam(box)[:4]
        return Polygon(c[:, [0, 2]])

    pa, pb = poly(g), poly(d)
    inter = pa.intersection(pb).area
    if metric == "bev":
        union = pa.area + pb.area - inter
        return inter / union if inter > 0 else 0.0
    (h1, w1, l1), (h2, w2, l2) = g["dimensions"], d["dimensions"]
    y1, y2 = g["location"][1], d["location"][1]
    dh = min(y1, y2) - max(y1 - h1, y2 - h2)
    if dh <= 0 or inter <= 0:
        return 0.0
    i3 = inter * dh
    return i3 / (h1 * w1 * l1 + h2 * w2 * l2 - i3)


def _objs(anno):
    n = len(anno["name"])
    return [{k: np.asarray(v)[i] for k, v in anno.items()} for i in range(n)]


def _flags(gts, dts, cls, diff):
    c = cls.lower()
    ig_g, ig_d, dc, n_valid = [], [], [], 0
    for g in gts:
        name = str(g["name"]).lower()
        height = g["bbox"][3] - g["bbox"][1]
        if name == c:
            vc = 1
        elif (c, name) in (("car", "van"), ("pedestrian", "person_sitting")):
            vc = 0
        else:
            vc = -1
        hard = (
            g["occluded"] > K.MAX_OCCLUSION[diff]
            or g["truncated"] > K.MAX_TRUNCATION[diff]
            or height <= K.MIN_HEIGHT[diff]
        )
        if vc == 1 and not hard:
            ig_g.append(0)
            n_valid += 1
        elif vc == 0 or (vc == 1 and hard):
            ig_g.append(1)
        else:
            ig_g.append(-1)
        if str(g["name"]) == "DontCare":
            dc.append(g["bbox"])
    for d in dts:
        height = abs(d["bbox"][3] - d["bbox"][1])
        if height < K.MIN_HEIGHT[diff]:
            ig_d.append(1)
        elif str(d["name"]).lower() == c:
            ig_d.append(0)
        else:
            ig_d.append(-1)
    return ig_g, ig_d, dc, n_valid


def _ref_frame(ov, gts, dts, ig_g, ig_d, dc, metric, theta, thresh, with_fp):
    nd = len(dts)
    assigned = [False] * nd
    below = [with_fp and dts[j]["score"] < thresh for j in range(nd)]
    tp = fp = 0
    sim = 0.0
    tp_scores = []
    for i, g in enumerate(gts):
        if ig_g[i] == -1:
            continue
        best, best_val, best_ov, took_ignored = -1, None, 0.0, False
        for j in range(nd):
            if ig_d[j] == -1 or assigned[j] or below[j] or not ov[i][j] > theta:
                continue
            if not with_fp:
                if best_val is None or dts[j]["score"] > best_val:
                    best, best_val = j, dts[j]["score"]
            elif ig_d[j] == 0 and (best == -1 or took_ignored or ov[i][j] > best_ov):
                best, best_ov, took_ignored = j, ov[i][j], False
            elif ig_d[j] == 1 and best == -1:
                best, took_ignored = j, True
        if best == -1:
            continue
        assigned[best] = True
        if ig_g[i] == 0 and ig_d[best] == 0:
            tp += 1
            tp_scores.append(dts[best]["score"])
            sim += (1 + math.cos(g["alpha"] - dts[best]["alpha"])) / 2
    if with_fp:
        for j in range(nd):
            if assigned[j] or ig_d[j] != 0 or below[j]:
                continue
            covered = False
            if metric == "bbox":
                for box in dc:
                    b = dts[j]["bbox"]
                    iw = min(b[2], box[2]) - max(b[0], box[0])
                    ih = min(b[3], box[3]) - max(b[1], box[1])
                    if iw > 0 and ih > 0 and iw * ih / ((b[2] - b[0]) * (b[3] - b[1])) > theta:
                        covered = True
            if not covered:
                fp += 1
    return tp, fp, sim, tp_scores


def _ref_thresholds(scores, n_gt):
    scores = sorted(scores, reverse=True)
    out, cur = [], 0.0
    for i, s in enumerate(scores):
        lr = (i + 1) / n_gt
        rr = (i + 2) / n_gt if i < len(scores) - 1 else lr
        if (rr - cur) < (cur - lr) and i < len(scores) - 1:
            continue
        out.append(s)
        cur += 1 / 40.0
    return out


_OV_CACHE: dict = {}


def _ref_overlaps(gt_annos, dt_annos, metric):
    key = (id(gt_annos), id(dt_annos), metric)
    if key not in _OV_CACHE:
        _OV_CACHE[key] = (
            gt_annos,
            dt_annos,
            [
                [[_ref_iou(metric, g, d) for d in _objs(da)] for g in _objs(ga)]
                for ga, da in zip(gt_annos, dt_annos)
            ],
        )
    return _OV_CACHE[key][2]


def _ref_curves(gt_annos, dt_annos, cls, metric, theta, diff):
    frames = []
    n_valid = 0
    all_scores = []
    overlaps = _ref_overlaps(gt_annos, dt_annos, metric)
    for ga, da, ov in zip(gt_annos, dt_annos, overlaps):
        gts, dts = _objs(ga), _objs(da)
        ig_g, ig_d, dc, nv = _flags(gts, dts, cls, diff)
        n_valid += nv
        frames.append((ov, gts, dts, ig_g, ig_d, dc))
        all_scores += _ref_frame(ov, gts, dts, ig_g, ig_d, dc, metric, theta, 0.0, False)[3]
    ths = _ref_thresholds(all_scores, n_valid)
    prec, aos = np.zeros(41), np.zeros(41)
    for k, t in enumerate(ths):
        tp = fp = 0
        sim = 0.0
        for f in frames:
            a, b, c, _ = _ref_frame(*f, metric, theta, t, True)
            tp, fp, sim = tp + a, fp + b, sim + c
        prec[k] = tp / (tp + fp) if tp + fp else 0.0
        aos[k] = sim / (tp + fp) if tp + fp else 0.0
    for k in range(41):
        prec[k] = prec[k:].max()
        aos[k] = aos[k:].max()
    return prec, aos


def _clustered(seed, frames=16):
    """Frames with crowded, overlapping objects and many competing detections (ties too)."""
    rng = np.random.default_rng(seed)
    classes = ["Car", "Van", "Pedestrian", "Person_sitting", "Cyclist", "DontCare"]
    gts, dts = [], []
    for _ in range(frames):
        n = int(rng.integers(0, 9))
        names = rng.choice(classes, n, p=[0.35, 0.1, 0.25, 0.05, 0.15, 0.1])
        cx, cz = rng.uniform(-4, 4), rng.uniform(8, 25)
        u0, v0 = rng.uniform(300, 800), rng.uniform(100, 200)
        g_objs = []
        for name in names:
            h, w, l = (1.5, 1.6, 3.9) if name in ("Car", "Van", "DontCare") else (1.7, 0.6, 0.9)
            x1, y1 = u0 + rng.normal(0, 25), v0 + rng.normal(0, 10)
            g_objs.append(
                dict(
                    name=name,
                    truncated=float(rng.choice([0.0, 0.0, 0.0, 0.2, 0.4, 0.6])),
                    occluded=int(rng.choice([0, 1, 2, 3], p=[0.5, 0.3, 0.15, 0.05])),
                    alpha=rng.uniform(-3, 3),
                    bbox=[x1, y1, x1 + rng.uniform(30, 150), y1 + rng.uniform(20, 120)],
                    dimensions=[h, w, l],
                    location=[cx + rng.normal(0, 0.8), 1.65, cz + rng.normal(0, 1.0)],
                    rotation_y=rng.uniform(-np.pi, np.pi),
                )
            )
        d_objs = []
        for o in g_objs * 2 + g_objs[:2]:
            if rng.random() < 0.25:
                continue
            b = np.asarray(o["bbox"]) + rng.normal(0, 6, 4)
            name = str(o["name"]) if rng.random() < 0.75 else str(rng.choice(classes[:5]))
            tie = rng.random() < 0.3
            d_objs.append(
                dict(
                    name="Car" if name == "DontCare" else name,
                    truncated=0.0,
                    occluded=0,
                    alpha=o["alpha"] + rng.normal(0, 0.3),
                    bbox=[b[0], b[1], max(b[2], b[0] + 1), max(b[3], b[1] + 1)],
                    dimensions=list(np.asarray(o["dimensions"]) * rng.normal(1, 0.08, 3)),
                    location=list(np.asarray(o["location"]) + rng.normal(0, 0.2, 3) * [1, 0.3, 1]),
                    rotation_y=o["rotation_y"] + rng.normal(0, 0.2),
                    score=float(rng.choice([0.3, 0.5, 0.7, 0.9]) if tie else rng.random()),
                )
            )
        gts.append(anno_from_objects(g_objs))
        dts.append(anno_from_objects(d_objs))
    return gts, dts


def _fast_curves(gt_annos, dt_annos, cls, metric, theta, diff):
    gt, dt = K._stack(gt_annos, "gt"), K._stack(dt_annos, "dt")
    ovs = K._compute_overlaps(gt, dt)
    ig_g, ig_d, nv = K._ignore_flags(gt, dt, cls, diff)
    step = np.arange(gt.name.size) - np.repeat(gt.offsets[:-1], np.diff(gt.offsets))
    dc = ovs.dontcare if metric == "bbox" else None
    return K._curves(gt, dt, ovs.metric[metric], ig_g, ig_d, nv, theta, dc, step)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_reference_on_crowded_frames(seed):
    gts, dts = _clustered(seed)
    for cls, metric, theta in [
        ("Car", "bbox", 0.7),
        ("Car", "bbox", 0.3),
        ("Car", "bev", 0.5),
        ("Car", "3d", 0.25),
        ("Pedestrian", "bbox", 0.5),
        ("Pedestrian", "bev", 0.25),
        ("Cyclist", "3d", 0.1),
    ]:
        for diff in range(3):
            ref_p, ref_a = _ref_curves(gts, dts, cls, metric, theta, diff)
            p, a = _fast_curves(gts, dts, cls, metric, theta, diff)
            np.testing.assert_allclose(
                p, ref_p, atol=1e-12, err_msg=f"{cls} {metric} {theta} {diff}"
            )
            np.testing.assert_allclose(a, ref_a, atol=1e-12, err_msg=f"aos {cls} {metric} {diff}")


def test_matches_reference_on_kitti_like_frames():
    gts, dts = make_benchmark_annos(frames=30, seed=3)
    res = K.evaluate(gts, dts)
    for cls in ("Car", "Pedestrian"):
        for block, suffix in enumerate(K.BLOCK_SUFFIX):
            for m, metric in enumerate(K.METRICS):
                theta = K.MIN_OVERLAPS[cls][block][m]
                for d, diff in enumerate(K.DIFFICULTIES):
                    p, a = _ref_curves(gts, dts, cls, metric, theta, d)
                    got = res[cls + suffix][metric]
                    assert got["R40"][diff] == pytest.approx(K.ap_r40(p), abs=1e-9)
                    assert got["R11"][diff] == pytest.approx(K.ap_r11(p), abs=1e-9)
                    if metric == "bbox":
                        assert res[cls + suffix]["aos"]["R40"][diff] == pytest.approx(
                            K.ap_r40(a), abs=1e-9
                        )


# ---------------------------------------------------------------------------
# hand-computed cases
# ---------------------------------------------------------------------------


def _car(x=0.0, z=20.0, ry=0.0, score=None, name="Car", occ=0, trunc=0.0, bbox=None, dims=None):
    d = dict(
        name=name,
        truncated=trunc,
        occluded=occ,
        alpha=ry,
        bbox=bbox if bbox is not None else [100.0 + 30 * x, 150.0, 200.0 + 30 * x, 200.0],
        dimensions=dims if dims is not None else [1.5, 1.6, 4.0],
        location=[x, 1.65, z],
        rotation_y=ry,
    )
    if score is not None:
        d["score"] = score
    return d


def _row_of_cars(n, **kw):
    return [_car(x=6.0 * i, **kw) for i in range(n)]


def _perfect(n):
    g = _row_of_cars(n)
    d = [dict(o, score=0.5 + 0.01 * i) for i, o in enumerate(g)]
    return [anno_from_objects(g)], [anno_from_objects(d)]


def test_perfect_detections_give_100():
    gts, dts = _perfect(41)
    res = K.evaluate(gts, dts, classes=["Car"])
    for key in ("Car", "Car@loose"):
        for metric in ("bbox", "bev", "3d", "aos"):
            for rule in ("R40", "R11"):
                for diff in K.DIFFICULTIES:
                    assert res[key][metric][rule][diff] == pytest.approx(100.0, abs=1e-12)
    # no pedestrians at all: AP 0
    res = K.evaluate(gts, dts, classes=["Pedestrian"])
    assert res["Pedestrian"]["3d"]["R40"]["easy"] == 0.0


@pytest.mark.parametrize(
    "n, r40, r11", [(40, 97.5, 1000 / 11), (11, 25.0, 300 / 11), (1, 0.0, 100 / 11)]
)
def test_few_ground_truths_cap_the_ap(n, r40, r11):
    # with n < 41 GT the devkit samples only n thresholds: precision index k < n
    gts, dts = _perfect(n)
    res = K.evaluate(gts, dts, classes=["Car"])
    assert res["Car"]["3d"]["R40"]["moderate"] == pytest.approx(r40)
    assert res["Car"]["3d"]["R11"]["moderate"] == pytest.approx(r11)


def test_thresholds_rule():
    # recall steps of 1/40 with 80 GT: every second score is kept
    th = K.thresholds_from_scores(np.linspace(1, 0.01, 80), 80)
    assert th.size == 41
    assert th[0] == 1.0 and th[-1] == pytest.approx(0.01)
    np.testing.assert_allclose(th, _ref_thresholds(list(np.linspace(1, 0.01, 80)), 80))
    assert K.thresholds_from_scores(np.zeros(0), 5).size == 0


def test_false_positive_halves_precision():
    g = _row_of_cars(41)
    d = [dict(o, score=0.5) for o in g]
    fp = [
        dict(
            o,
            location=[o["location"][0] + 3.0, 1.65, 20.0],
            bbox=[b + 90.0 if k % 2 == 0 else b for k, b in enumerate(o["bbox"])],
            score=0.9,
        )
        for o in g
    ]
    res = K.evaluate([anno_from_objects(g)], [anno_from_objects(d + fp)], classes=["Car"])
    # 41 TP at 0.5 and 41 FP at 0.9: at every threshold precision = 41 / 82
    assert res["Car"]["3d"]["R40"]["easy"] == pytest.approx(50.0)
    # the FP boxes overlap their GT by IoU 1/7 in BEV and 0.05 in 2D: FP in every metric
    assert res["Car"]["bbox"]["R40"]["easy"] == pytest.approx(50.0)


@pytest.mark.parametrize(
    "shift, strict, loose", [(0.0, 100.0, 100.0), (0.9, 0.0, 100.0), (2.5, 0.0, 0.0)]
)
def test_shifted_boxes_against_thresholds(shift, strict, loose):
    # a 4 m long car shifted along its length by s: BEV IoU = (4 - s) / (4 + s)
    # 0.9 m -> 0.63 (below 0.7, above 0.5); 2.5 m -> 0.23 (below 0.5)
    g = _row_of_cars(41)
    d = [dict(o, location=[o["location"][0] + shift, 1.65, 20.0], score=0.5) for o in g]
    res = K.evaluate([anno_from_objects(g)], [anno_from_objects(d)], classes=["Car"])
    for metric in ("bev", "3d"):
        assert res["Car"][metric]["R40"]["moderate"] == pytest.approx(strict)
        assert res["Car@loose"][metric]["R40"]["moderate"] == pytest.approx(loose)
    assert res["Car"]["bbox"]["R40"]["moderate"] == pytest.approx(100.0)  # 2D boxes are unchanged


@pytest.mark.parametrize("y2, ap", [(50.0, 0.0), (50.01, 100.0)])
def test_overlap_must_be_strictly_above_threshold(y2, ap):
    # 2D IoU of [0,0,100,100] and [0,0,100,50] is exactly 0.5: no match at 0.5
    g = [_car(name="Pedestrian", bbox=[0.0, 0.0, 100.0, 100.0], x=3.0 * i) for i in range(41)]
    d = [dict(o, bbox=[0.0, 0.0, 100.0, y2], score=0.5) for o in g]
    assert iou_2d_paired(np.array(g[0]["bbox"]), np.array(d[0]["bbox"])) == (
        0.5 if ap == 0 else 0.5001
    )
    res = K.evaluate([anno_from_objects(g)], [anno_from_objects(d)], ["Pedestrian"])
    assert res["Pedestrian"]["bbox"]["R40"]["easy"] == pytest.approx(ap)


def test_score_tie_in_threshold_pass_takes_first_detection():
    # GT1 [0,100] and GT2 [50,150] (x ranges); det A [25,125] overlaps both (IoU 0.6),
    # det B = GT1. Equal scores: the threshold pass gives GT1 the first detection (A), so
    # GT2 has no candidate left and only one TP score is collected: 1 threshold, R40 = 0.
    # (Taking B would give two thresholds and R40 = 2.5.) The FP pass then matches both.
    g = [
        _car(name="Pedestrian", bbox=[0.0, 0.0, 100.0, 100.0]),
        _car(name="Pedestrian", bbox=[50.0, 0.0, 150.0, 100.0], x=5.0),
    ]
    d = [dict(g[0], bbox=[25.0, 0.0, 125.0, 100.0], score=0.8), dict(g[0], score=0.8)]
    res = K.evaluate([anno_from_objects(g)], [anno_from_objects(d)], ["Pedestrian"])
    assert res["Pedestrian"]["bbox"]["R40"]["easy"] == 0.0
    assert res["Pedestrian"]["bbox"]["R11"]["easy"] == pytest.approx(100 / 11)
    p, _ = _ref_curves([anno_from_objects(g)], [anno_from_objects(d)], "Pedestrian", "bbox", 0.5, 0)
    assert K.ap_r11(p) == pytest.approx(100 / 11)


def test_difficulty_filtering():
    # 41 cars occluded level 1: ignored for easy, valid for moderate and hard
    g = _row_of_cars(41, occ=1)
    d = [dict(o, score=0.5) for o in g]
    res = K.evaluate([anno_from_objects(g)], [anno_from_objects(d)], classes=["Car"])
    r = res["Car"]["3d"]["R40"]
    assert r["easy"] == 0.0 and r["moderate"] == pytest.approx(100.0) and r["hard"] == 100.0
    # 2D height 30 px: too small for easy (40), fine for moderate (25)
    g = _row_of_cars(41, bbox=[10.0, 100.0, 60.0, 130.0])
    d = [dict(o, score=0.5) for o in g]
    res = K.evaluate([anno_from_objects(g)], [anno_from_objects(d)], classes=["Car"])
    assert res["Car"]["3d"]["R40"]["easy"] == 0.0
    assert res["Car"]["3d"]["R40"]["moderate"] == pytest.approx(100.0)
    # truncation 0.4: hard only
    g = _row_of_cars(41, trunc=0.4)
    d = [dict(o, score=0.5) for o in g]
    r = K.evaluate([anno_from_objects(g)], [anno_from_objects(d)], ["Car"])["Car"]["bev"]["R40"]
    assert (r["easy"], r["moderate"]) == (0.0, 0.0) and r["hard"] == pytest.approx(100.0)


def test_ignored_detections_and_neighbours_are_not_false_positives():
    good = _row_of_cars(41)
    dets = [dict(o, score=0.5) for o in good]
    # a detected Van GT (neighbour class) and a detection too small for easy (height 20 px)
    extra_gt = [_car(x=300.0, name="Van")]
    extra_det = [
        dict(extra_gt[0], name="Car", score=0.9),
        _car(x=400.0, bbox=[0.0, 0.0, 50.0, 20.0], score=0.95),
    ]
    res = K.evaluate(
        [anno_from_objects(good + extra_gt)], [anno_from_objects(dets + extra_det)], ["Car"]
    )
    assert res["Car"]["3d"]["R40"]["easy"] == pytest.approx(100.0)


def test_dontcare_only_suppresses_bbox_false_positives():
    good = _row_of_cars(41)
    dets = [dict(o, score=0.5) for o in good]
    dc = dict(_car(x=500.0, name="DontCare", bbox=[1000.0, 100.0, 1100.0, 200.0]))
    fp = _car(x=500.0, bbox=[1010.0, 110.0, 1090.0, 190.0], score=0.9)  # inside the region
    res = K.evaluate([anno_from_objects(good + [dc])], [anno_from_objects(dets + [fp])], ["Car"])
    assert res["Car"]["bbox"]["R40"]["easy"] == pytest.approx(100.0)
    assert res["Car"]["3d"]["R40"]["easy"] == pytest.approx(100 * 41 / 42)


def test_empty_frames():
    gts, dts = _perfect(41)
    empty = anno_from_objects([])
    res_a = K.evaluate(gts, dts, ["Car"])
    res_b = K.evaluate([empty] + gts + [empty], [empty] + dts + [empty], ["Car"])
    assert res_a == res_b
    # nothing at all
    res = K.evaluate([empty, empty], [empty, empty])
    assert res["Car"]["3d"]["R40"]["easy"] == 0.0
    # ground truth but no detections
    res = K.evaluate(gts, [empty])
    assert res["Car"]["bbox"]["R11"]["hard"] == 0.0
    with pytest.raises(ValueError, match="frames"):
        K.evaluate(gts, [empty, empty])


def test_aos_of_flipped_heading_is_zero():
    g = _row_of_cars(41)
    d = [dict(o, alpha=o["alpha"] + np.pi, score=0.5) for o in g]
    res = K.evaluate([anno_from_objects(g)], [anno_from_objects(d)], ["Car"])
    assert res["Car"]["bbox"]["R40"]["easy"] == pytest.approx(100.0)
    assert res["Car"]["aos"]["R40"]["easy"] == pytest.approx(0.0, abs=1e-9)


def test_unknown_class():
    gts, dts = _perfect(2)
    with pytest.raises(ValueError, match="unknown class"):
        K.evaluate(gts, dts, ["Bus"])


# ---------------------------------------------------------------------------
# files and command line
# ---------------------------------------------------------------------------


def _write_set(tmp_path, frames=6, seed=5):
    gts, dts = make_benchmark_annos(frames=frames, seed=seed)
    write_annos(tmp_path, gts, dts)
    return gts, dts


def test_evaluate_dirs_matches_in_memory(tmp_path):
    _write_set(tmp_path)
    res = K.evaluate_dirs(tmp_path / "label_2", tmp_path / "det", tmp_path / "val.txt")
    # the files hold 2-decimal values: re-read them for the in-memory reference
    ids = [f"{i:06d}" for i in range(6)]
    gts = K.load_annos(tmp_path / "label_2", ids)
    dts = K.load_annos(tmp_path / "det", ids)
    assert res == K.evaluate(gts, dts)
    # without a split file every label file is used
    assert K.evaluate_dirs(tmp_path / "label_2", tmp_path / "det") == res


def test_missing_detection_file_is_an_empty_frame(tmp_path):
    gts, dts = _perfect(41)
    (tmp_path / "gt").mkdir()
    (tmp_path / "dt").mkdir()
    write_label_file(tmp_path / "gt" / "000000.txt", gts[0])
    write_label_file(tmp_path / "gt" / "000001.txt", gts[0])
    write_label_file(tmp_path / "dt" / "000000.txt", dts[0], with_score=True)
    (tmp_path / "split.txt").write_text("000000\n000001\n")
    with pytest.warns(UserWarning, match="1 of 2 frames have no detection file"):
        res = K.evaluate_dirs(tmp_path / "gt", tmp_path / "dt", tmp_path / "split.txt", ["Car"])
    # 82 GT, 41 found: precision 1 up to recall 0.5
    assert res["Car"]["3d"]["R40"]["easy"] == pytest.approx(50.0, abs=2.6)


def test_bad_files_name_file_and_line(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "dt").mkdir()
    (tmp_path / "gt" / "000000.txt").write_text(
        "Car 0.00 0 0.1 10 10 50 50 1.5 1.6 4.0 1 1.65 20 0.1\nCar 0.00 0 0.1 10 10\n"
    )
    with pytest.raises(KittiFormatError, match=r"000000.txt:2: expected 15 or 16 fields"):
        K.evaluate_dirs(tmp_path / "gt", tmp_path / "dt")
    (tmp_path / "gt" / "000000.txt").write_text(
        "Car 0.00 0 x 10 10 50 50 1.5 1.6 4.0 1 1.65 20 0.1\n"
    )
    with pytest.raises(KittiFormatError, match=r"000000.txt:1: .*'x' is not a number"):
        K.evaluate_dirs(tmp_path / "gt", tmp_path / "dt")
    (tmp_path / "gt" / "000000.txt").write_text("")
    (tmp_path / "split.txt").write_text("000000\n000007\n")
    with pytest.raises(KittiFormatError, match=r"split.txt:2: frame '000007' has no label file"):
        K.evaluate_dirs(tmp_path / "gt", tmp_path / "dt", tmp_path / "split.txt")
    with pytest.raises(KittiFormatError, match="not found"):
        K.evaluate_dirs(tmp_path / "nope", tmp_path / "dt")


def test_cli_writes_json_and_table(tmp_path, capsys):
    import argparse

    _write_set(tmp_path)
    parser = argparse.ArgumentParser()
    K.configure_parser(parser)
    out = tmp_path / "res.json"
    args = parser.parse_args(
        [
            "--label-dir", str(tmp_path / "label_2"),
            "--det-dir", str(tmp_path / "det"),
            "--split-file", str(tmp_path / "val.txt"),
            "--classes", "Car,Pedestrian",
            "--json", str(out),
        ]
    )  # fmt: skip
    assert K.run_cli(args) == 0
    table = capsys.readouterr().out
    assert "Car AP_R40@0.70, 0.70, 0.70:" in table and "Pedestrian AP@0.50, 0.25, 0.25:" in table
    data = json.loads(out.read_text())
    assert set(data) == {"Car", "Car@loose", "Pedestrian", "Pedestrian@loose"}
    assert set(data["Car"]) == {"3d", "bev", "bbox", "aos"}
    assert set(data["Car"]["3d"]) == {"R40", "R11"}
    assert set(data["Car"]["3d"]["R40"]) == {"easy", "moderate", "hard"}
    bad = parser.parse_args(["--label-dir", str(tmp_path / "x"), "--det-dir", str(tmp_path)])
    assert K.run_cli(bad) == 1


def test_eval_does_not_import_torch():
    import subprocess

    code = "import sys, mononerd.eval.kitti; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_command_line_end_to_end(tmp_path, capsys):
    """``mononerd make-synthetic`` then ``mononerd eval-kitti`` of the labels against
    themselves (with a score: detection lines need one)."""
    from mononerd.cli import main

    root = tmp_path / "synth"
    make = ["make-synthetic", "--out", str(root), "--frames", "3", "--size", "96x320", "--quiet"]
    assert main(make) == 0
    labels = root / "training" / "label_2"
    out = tmp_path / "res.json"
    split = root / "ImageSets" / "val.txt"
    ev = ["eval-kitti", "--label-dir", str(labels), "--det-dir", str(labels)]
    assert main(ev + ["--split-file", str(split)]) == 1
    assert "000001.txt:1: detection line without a score" in capsys.readouterr().err
    dets = tmp_path / "det"
    dets.mkdir()
    for p in labels.iterdir():
        (dets / p.name).write_text("".join(ln + " 1.0\n" for ln in p.read_text().splitlines()))
    ev = ["eval-kitti", "--label-dir", str(labels), "--det-dir", str(dets)]
    assert main(ev + ["--split-file", str(split), "--json", str(out)]) == 0
    assert "Car AP_R40@0.70, 0.70, 0.70:" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert set(data) >= {"Car", "Car@loose", "Pedestrian", "Cyclist@loose"}


def test_benchmark_row_small():
    row = eval_kitti_benchmark_row(frames=40)
    assert row["frames"] == 40 and row["gt"] > 100 and row["detections"] > 500
    assert row["seconds"] > 0 and row["seconds_with_files"] > 0


def test_detection_folder_without_any_frame_file_is_an_error(tmp_path, capsys):
    """Pointing at the run folder instead of its data/ subfolder must not score zeros."""
    from mononerd.cli import main

    _write_set(tmp_path)
    run = tmp_path / "run"
    (run / "data").mkdir(parents=True)
    for p in (tmp_path / "det").iterdir():
        (run / "data" / p.name).write_text(p.read_text())
    with pytest.raises(KittiFormatError, match=r"none of the 6 frames.*data/ subfolder"):
        K.evaluate_dirs(tmp_path / "label_2", run, tmp_path / "val.txt")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(KittiFormatError, match=r"empty: detection folder holds none") as err:
        K.evaluate_dirs(tmp_path / "label_2", empty, tmp_path / "val.txt")
    assert "subfolder" not in str(err.value)
    argv = ["eval-kitti", "--label-dir", str(tmp_path / "label_2"), "--det-dir", str(run)]
    assert main(argv) == 1
    assert "data/ subfolder" in capsys.readouterr().err
    assert K.evaluate_dirs(tmp_path / "label_2", run / "data", tmp_path / "val.txt")


def test_some_missing_detection_files_warn_with_count_and_ids(tmp_path):
    _write_set(tmp_path, frames=8)
    for fid in ("000002", "000005"):
        (tmp_path / "det" / f"{fid}.txt").unlink()
    with pytest.warns(UserWarning, match=r"2 of 8 frames have no detection file.*000002, 000005"):
        K.evaluate_dirs(tmp_path / "label_2", tmp_path / "det", tmp_path / "val.txt")


# ---------------------------------------------------------------------------
# agreement with the official devkit (numbers it computed, committed as a fixture)
# ---------------------------------------------------------------------------
def test_matches_the_official_devkit_fixture():
    """60 synthetic frames (GT with DontCare regions, Vans, truncated and occluded objects;
    noisy detections) and the AP_R40 the official KITTI devkit computed for them
    (``tests/eval/data/official_devkit_r40.json.gz``, see its ``what``): the strict
    block of :func:`evaluate` gives the same numbers. The devkit writes precisions with
    6 decimals, so the APs agree to about 1e-4 points."""
    import gzip
    from pathlib import Path

    from mononerd.data.kitti_format import parse_label_lines

    path = Path(__file__).parent / "data" / "official_devkit_r40.json.gz"
    doc = json.loads(gzip.decompress(path.read_bytes()))
    gt = [parse_label_lines(f["gt"], f"{f['id']} (gt)") for f in doc["frames"]]
    dt = [parse_label_lines(f["det"], f"{f['id']} (det)", require_score=True)
          for f in doc["frames"]]
    res = K.evaluate(gt, dt)
    checked = 0
    for key, want in doc["ap_r40"].items():
        cls, metric = key.split("/")
        got = [res[cls][metric]["R40"][d] for d in K.DIFFICULTIES]
        np.testing.assert_allclose(got, want, atol=2e-4, err_msg=key)
        checked += 1
    assert checked == 12
