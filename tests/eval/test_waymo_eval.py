"""Tests of the Waymo metrics (mononerd.eval.waymo).

The fixture (``waymo_public.json.gz``, 150 frames) carries the official op's
numbers (``waymo_public.official.json``); the rule tests use small scenes whose
AP / APH follow by hand from the op's definitions (``SPEC.md``), several of them
the op's own probe cases. Where ``waymo_open_dataset`` imports, an extra test
compares with the op on generated frames.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mononerd.benchmarks.eval_waymo import (
    compare,
    make_crowded_frames,
    make_waymo_frames,
    max_difference,
    official_available,
    rows,
)
from mononerd.cli import main
from mononerd.eval import waymo as W

DATA = Path(__file__).parent / "data"


def _cells(result):
    for c in result:
        for t in result[c]:
            for lv in result[c][t]:
                for r in result[c][t][lv]:
                    for m in ("AP", "APH"):
                        yield (c, t, lv, r, m), result[c][t][lv][r][m]


def _box(x, y=0.0, z=0.0, l=4.0, w=2.0, h=1.5, heading=0.0):
    return [x, y, z, l, w, h, heading]


def _frame(gt=(), pred=(), fid="f0"):
    """gt: (box, class, points[, difficulty]); pred: (box, class, score)."""
    f = {"frame_id": fid}
    if gt:
        f["gt_boxes"] = [g[0] for g in gt]
        f["gt_classes"] = [g[1] for g in gt]
        f["gt_num_points"] = [g[2] for g in gt]
        f["gt_difficulty"] = [g[3] if len(g) > 3 else 0 for g in gt]
    if pred:
        f["pred_boxes"] = [p[0] for p in pred]
        f["pred_classes"] = [p[1] for p in pred]
        f["pred_scores"] = [p[2] for p in pred]
    return f


def _ap(result, cls="Vehicle", iou="iou_0.7", level="LEVEL_1", rng="ALL"):
    cell = result[cls][iou][level][rng]
    return cell["AP"], cell["APH"]


# --------------------------------------------------------------------------- fixture
def test_public_fixture_matches_the_official_op_in_every_cell():
    ours = W.evaluate(DATA / "waymo_public.json.gz")
    ref = json.loads((DATA / "waymo_public.official.json").read_text())["metrics"]
    got, want = dict(_cells(ours)), dict(_cells(ref))
    assert set(got) == set(want) and len(want) == 2 * (4 * 2 * 4)  # 4 class/IoU x L x R
    bad = {k: (got[k], want[k]) for k in want if abs(got[k] - want[k]) > 1e-6}
    assert not bad


def test_result_layout():
    res = W.evaluate([])
    assert list(res) == ["Vehicle", "Pedestrian", "Cyclist"]
    assert list(res["Vehicle"]) == ["iou_0.7", "iou_0.5"]
    assert list(res["Pedestrian"]) == ["iou_0.5"] and list(res["Cyclist"]) == ["iou_0.5"]
    for c in res:
        for t in res[c]:
            assert list(res[c][t]) == ["LEVEL_1", "LEVEL_2"]
            for lv in res[c][t]:
                assert list(res[c][t][lv]) == ["ALL", "[0, 30)", "[30, 50)", "[50, +inf)"]
    assert all(v == 0.0 for _, v in _cells(res))  # no GT: AP 0, no NaN


# --------------------------------------------------------------------------- IoU
def test_iou_hand_values():
    a = _box(0.0, l=2, w=2, h=2)
    assert W.box_iou_3d(a, a) == pytest.approx(1.0, abs=1e-7)
    assert W.box_iou_3d(a, _box(1.0, l=2, w=2, h=2)) == pytest.approx(1 / 3, abs=1e-7)
    # a square and the same square turned by 45 degrees: octagon 8 (sqrt 2 - 1)
    rot = _box(0.0, l=2, w=2, h=2, heading=math.pi / 4)
    assert W.box_iou_3d(a, rot) == pytest.approx(1 / math.sqrt(2), abs=1e-6)
    # half the height overlapping: 4 / (8 + 8 - 4)
    assert W.box_iou_3d(a, _box(0.0, z=1.0, l=2, w=2, h=2)) == pytest.approx(1 / 3, abs=1e-7)
    # a length-axis heading: 4 x 2 box turned by 90 degrees vs a 2 x 4 box
    assert W.box_iou_3d(_box(0, l=4, w=2, heading=math.pi / 2),
                        _box(0, l=2, w=4)) == pytest.approx(1.0, abs=1e-6)


def test_iou_special_cases_give_zero():
    a = _box(0.0, l=2, w=2, h=2)
    # closed z intervals that only touch: overlap 0 -> IoU 0; disjoint -> 0
    assert W.box_iou_3d(a, _box(0.0, z=2.0, l=2, w=2, h=2)) == 0.0
    assert W.box_iou_3d(a, _box(0.0, z=3.0, l=2, w=2, h=2)) == 0.0
    for dim in (3, 4, 5):  # length, width or height <= 0.01 on either box
        tiny = list(a)
        tiny[dim] = 0.01
        assert W.box_iou_3d(a, tiny) == 0.0 and W.box_iou_3d(tiny, a) == 0.0
        tiny[dim] = 0.0101
        assert W.box_iou_3d(a, tiny) > 0.0
        huge = list(a)
        huge[dim] = 1e6
        assert W.box_iou_3d(a, huge) == 0.0
    assert W.box_iou_3d(a, _box(10.0)) == 0.0


def test_wrong_class_is_an_fp_and_an_fn():
    box, ped = _box(10.0), _box(20.0, l=0.8, w=0.8, h=1.7)
    # the Vehicle box predicted as a Pedestrian (0.9) above a found Pedestrian (0.5):
    # Vehicle recall 0; Pedestrian: an FP above the TP -> P 0.5 at R 1, AP 0.5
    res = W.evaluate([_frame(gt=[(box, "Vehicle", 50), (ped, "Pedestrian", 50)],
                             pred=[(box, "Pedestrian", 0.9), (ped, "Pedestrian", 0.5)])])
    assert _ap(res) == (0.0, 0.0)
    assert _ap(res, "Pedestrian", "iou_0.5") == pytest.approx((0.5, 0.5), abs=1e-6)
    res = W.evaluate([_frame(gt=[(box, "Vehicle", 50)], pred=[(box, "Vehicle", 0.9)])])
    assert _ap(res) == pytest.approx((1.0, 1.0), abs=1e-6)


def test_iou_exactly_at_the_threshold_matches():
    # 8.5 x 2 x 1.5 boxes 1.5 m apart: 21 / (51 - 21) = 0.7 (float32 0.7 exactly)
    g, p = _box(10.0, l=8.5), _box(11.5, l=8.5)
    assert float(W.box_iou_3d(g, p)) == float(np.float32(0.7))
    res = W.evaluate([_frame(gt=[(g, "Vehicle", 50)], pred=[(p, "Vehicle", 0.5)])])
    assert _ap(res)[0] == pytest.approx(1.0, abs=1e-6)
    res = W.evaluate([_frame(gt=[(g, "Vehicle", 50)], pred=[(_box(11.51, l=8.5), "Vehicle", .5)])])
    assert _ap(res) == (0.0, 0.0)


# --------------------------------------------------------------------------- AP
def test_average_precision_gap_filling_by_hand():
    # points (P 1, R 0.2) and (P 0.5, R 0.6): the gap 0.2 .. 0.6 is filled every 0.05
    # with the higher recall's precision 0.5, then one ramp of 0.05 up to 1:
    # 0.35 * 0.5 + 0.05 * 0.75 + 0.2 * 1 = 0.4125 (a step curve would give 0.4, a
    # straight trapezoid 0.5)
    assert W.average_precision([1.0, 0.5], [0.2, 0.6]) == pytest.approx(0.4125, abs=1e-6)
    # a single point: flat below it, nothing beyond it
    assert W.average_precision([1.0], [0.5]) == pytest.approx(0.5, abs=1e-6)
    assert W.average_precision([0.25], [1.0]) == pytest.approx(0.25, abs=1e-6)
    # gaps of exactly 0.05 are not filled: (1, 0.05), (0.5, 0.1) -> 0.05*1 + 0.05*0.75
    assert W.average_precision([1.0, 0.5], [0.05, 0.1]) == pytest.approx(0.0875, abs=1e-6)
    assert W.average_precision([], []) == 0.0


def test_score_cutoffs_are_double_products_rounded_to_float32():
    assert W.SCORE_CUTOFFS.dtype == np.float32 and W.SCORE_CUTOFFS.size == 101
    assert W.SCORE_CUTOFFS[57] == np.float32(0.57) and W.SCORE_CUTOFFS[-1] == 1.0
    f32_products = np.arange(100, dtype=np.float32) * np.float32(0.01)
    assert int(np.sum(W.SCORE_CUTOFFS[:100] != f32_products)) == 30


def test_a_score_on_a_cutoff_counts_at_that_cutoff():
    # TP 0.57, FP 0.565: at cutoff 0.57 the TP counts alone (P 1, R 1): AP 1 (with
    # "score > cutoff" it would only count with the FP: AP 0.5). Swapped: the FP alone
    # at 0.57 (R 0), both below: AP 0.5.
    g = _box(10.0)
    res = W.evaluate([_frame(gt=[(g, "Vehicle", 50)],
                             pred=[(g, "Vehicle", 0.57), (_box(20.0), "Vehicle", 0.565)])])
    assert _ap(res)[0] == pytest.approx(1.0, abs=1e-6)
    res = W.evaluate([_frame(gt=[(g, "Vehicle", 50)],
                             pred=[(g, "Vehicle", 0.565), (_box(20.0), "Vehicle", 0.57)])])
    assert _ap(res)[0] == pytest.approx(0.5, abs=1e-6)


# --------------------------------------------------------------------------- matching
def test_hungarian_reassigns_where_score_first_would_not():
    # P1 (0.9) overlaps G1 by IoU 0.739 and G2 by 0.538; P2 (0.8) only G1 (0.6).
    # Score-first: P1-G1, P2 unmatched (AP 0.5 at IoU 0.5); the IoU-sum maximum is
    # P1-G2 + P2-G1: both matched, AP 1.
    cube = {"l": 2.0, "w": 2.0, "h": 2.0}
    g1, g2 = _box(10.0, **cube), _box(10.9, **cube)
    p1, p2 = _box(10.3, **cube), _box(9.5, **cube)
    assert float(W.box_iou_3d(p1, g1)) == pytest.approx(1.7 / 2.3, abs=1e-6)
    res = W.evaluate([_frame(gt=[(g1, "Vehicle", 50), (g2, "Vehicle", 50)],
                             pred=[(p1, "Vehicle", 0.9), (p2, "Vehicle", 0.8)])])
    assert _ap(res, iou="iou_0.5") == pytest.approx((1.0, 1.0), abs=1e-6)


def test_low_score_better_box_takes_the_gt_and_matching_is_redone_per_cutoff():
    # P1 (0.9, heading flipped, IoU 0.8) and P2 (0.3, right heading, IoU 0.95):
    # cutoffs <= 0.3: P2 is the TP (HA 1), P1 an FP -> P_H 0.5 at R 1; above: P1 TP
    # with HA 0 -> P_H 0. APH 0.5 (score-first would give 0), AP 1.
    g = _box(10.0)
    p1 = _box(10.0 + 4 * (1 - 0.8) / (1 + 0.8), heading=math.pi)  # 1D IoU (4-d)/(4+d)
    p2 = _box(10.0 + 4 * (1 - 0.95) / (1 + 0.95))
    res = W.evaluate([_frame(gt=[(g, "Vehicle", 50)],
                             pred=[(p1, "Vehicle", 0.9), (p2, "Vehicle", 0.3)])])
    assert _ap(res) == pytest.approx((1.0, 0.5), abs=1e-6)


def test_iou_sum_beats_the_number_of_matches():
    # 2 m cubes along x (IoU (2 - d) / (2 + d) for a shift d): G3 -0.6, G1 0, G2 0.6;
    # P1 = G1, P2 = G2, P3 at 1.2. The 3-match P1-G3, P2-G1, P3-G2 sums 3 x 0.538;
    # P1-G1 + P2-G2 sums 2: 2 TP, 1 FP, 1 FN -> P 2/3 at R 2/3: AP 4/9 (not 1).
    cube = {"l": 2.0, "w": 2.0, "h": 2.0}
    g3, g1, g2 = _box(9.4, **cube), _box(10.0, **cube), _box(10.6, **cube)
    p3 = _box(11.2, **cube)
    res = W.evaluate([_frame(gt=[(g1, "Vehicle", 50), (g2, "Vehicle", 50), (g3, "Vehicle", 50)],
                             pred=[(g1, "Vehicle", 0.5), (g2, "Vehicle", 0.5),
                                   (p3, "Vehicle", 0.5)])])
    assert _ap(res, iou="iou_0.5")[0] == pytest.approx(4 / 9, abs=1e-6)


def test_tied_predictions_go_to_the_first_listed_as_in_the_op():
    # two identical predictions of GT A (one with the heading flipped; scores 0.9 and
    # 0.5), GT B found at 0.3. AP 0.841667 either way (0.45 x 2/3 + a 0.05 ramp + 0.5);
    # APH depends on who takes A while both are present: the first listed, whatever its
    # score (the op: 0.6667 with the good one first, 0.3333 with the flipped one first)
    a, b = _box(10.0), _box(30.0)
    good, flip = _box(10.2), _box(10.2, heading=math.pi)
    gt = [(a, "Vehicle", 50), (b, "Vehicle", 50)]
    for first, second, aph in (((good, 0.5), (flip, 0.9), 2 / 3),
                               ((flip, 0.9), (good, 0.5), 1 / 3)):
        pred = [(first[0], "Vehicle", first[1]), (second[0], "Vehicle", second[1]),
                (_box(30.1), "Vehicle", 0.3)]
        res = W.evaluate([_frame(gt=gt, pred=pred)])
        assert _ap(res) == pytest.approx((0.841667, aph), abs=1e-6)
    # one prediction, two identical GT (LEVEL_2 first): the first GT is matched, so the
    # LEVEL_1 GT is missed at LEVEL_1 (the op: L1 AP 0.5)
    res = W.evaluate([_frame(gt=[(a, "Vehicle", 3), (a, "Vehicle", 50)],
                             pred=[(good, "Vehicle", 0.5)])])
    assert _ap(res, level="LEVEL_1")[0] == pytest.approx(0.5, abs=1e-6)



def test_a_tie_is_decided_by_an_unmatched_prediction_listed_before_as_in_the_op():
    # one prediction, two identical GT (LEVEL_2 first), as above, plus a prediction
    # that matches nothing (score 0.6): listed first, its all-zero row takes column
    # 0 in the op's solver, so the good prediction is matched to the LEVEL_1 GT; listed
    # last, it changes nothing. The op's numbers (LEVEL_1 AP 0.5 / 0.25; LEVEL_2 0.25):
    a, fp, good = _box(10.0), _box(40.0), _box(10.2)
    gt = [(a, "Vehicle", 3), (a, "Vehicle", 50)]
    for pred, l1 in (([(fp, "Vehicle", 0.6), (good, "Vehicle", 0.5)], 0.5000000596046448),
                     ([(good, "Vehicle", 0.5), (fp, "Vehicle", 0.6)], 0.2500000298023224)):
        res = W.evaluate([_frame(gt=gt, pred=pred)])
        assert _ap(res, level="LEVEL_1") == (l1, l1)
        assert _ap(res, level="LEVEL_2") == (0.2500000298023224, 0.2500000298023224)


def test_exact_copies_tied_to_two_gt_are_assigned_as_in_the_op():
    # three predictions with equal quantised weights to both GT (522931 and 531214;
    # the last two exact copies, the first turned by pi), scores 0.43, 0.79, 0.33: the
    # op's solver gives the better GT to the first row of each cutoff's matrix, which
    # decides the heading accuracies. SciPy's solver chose another of the equal-weight
    # assignments here (APH 0.42399). The op's numbers, equal to the last bit:
    gt = [([22.2396, -3.1043, 1.0476, 1.0319, 0.8481, 1.5782, -1.5918], "Pedestrian", 7, 0),
          ([22.0452, -3.1561, 1.0803, 0.977, 0.9119, 1.7868, -3.229], "Pedestrian", 10, 1)]
    box = [22.1068, -3.3093, 1.0629, 1.0322, 0.8273, 1.5094]
    pred = [(box + [-1.9832], "Pedestrian", 0.43), (box + [1.1584], "Pedestrian", 0.79),
            (box + [1.1584], "Pedestrian", 0.33)]
    ious = W.box_iou_3d(np.array([p[0] for p in pred])[:, None], np.array([g[0] for g in gt]))
    assert np.all(np.floor(ious * np.float32(1e6) + 0.5) == [[522931, 531214]])
    res = W.evaluate([_frame(gt=gt, pred=pred)])
    for level in W.LEVELS:
        for rng in ("ALL", "[0, 30)"):
            assert _ap(res, "Pedestrian", "iou_0.5", level, rng) == (1.0000001192092896,
                                                                     0.3810981810092926)


# --------------------------------------------------------------------------- ranges
def test_range_buckets_are_3d_and_half_open():
    boxes = np.array([_box(29.99), _box(29.99, z=1.0), _box(30.0), _box(49.999),
                      _box(0.0, y=50.0), _box(3.0, y=-4.0)])
    assert W.range_buckets(boxes).tolist() == [0, 1, 1, 1, 2, 0]


def test_range_buckets_apply_to_gt_and_predictions_alike():
    # GT at 29.9 m, its detection at 30.2 m (IoU 0.86): TP overall; FN in [0, 30) and
    # FP in [30, 50) (which has no GT: AP 0)
    g, p = _box(29.9), _box(30.2)
    res = W.evaluate([_frame(gt=[(g, "Vehicle", 50)], pred=[(p, "Vehicle", 0.8)])])
    assert _ap(res, rng="ALL") == pytest.approx((1.0, 1.0), abs=1e-6)
    assert _ap(res, rng="[0, 30)") == (0.0, 0.0)
    assert _ap(res, rng="[30, 50)") == (0.0, 0.0)
    res = W.evaluate([_frame(gt=[(_box(40.0), "Vehicle", 50)], pred=[(_box(40.1), "Vehicle", .8)])])
    assert _ap(res, rng="[30, 50)") == pytest.approx((1.0, 1.0), abs=1e-6)
    assert _ap(res, rng="[0, 30)") == (0.0, 0.0)


# --------------------------------------------------------------------------- levels
def test_difficulty_levels_from_points_and_labels():
    levels = W.gt_difficulty_levels(np.array([1, 5, 6, 100, 3, 100]),
                                    np.array([0, 0, 0, 0, 1, 2]))
    assert levels.tolist() == [2, 2, 1, 1, 1, 2]


def test_level_2_includes_level_1():
    a, b = _box(10.0), _box(20.0)
    # a LEVEL_2 GT (3 points) detected, a LEVEL_1 GT missed: L1 recall 1/2 (the
    # detected L2 GT is still a TP); L2 the same
    res = W.evaluate([_frame(gt=[(a, "Vehicle", 3), (b, "Vehicle", 50)],
                             pred=[(a, "Vehicle", 0.9)])])
    assert _ap(res, level="LEVEL_1")[0] == pytest.approx(0.5, abs=1e-6)
    assert _ap(res, level="LEVEL_2")[0] == pytest.approx(0.5, abs=1e-6)
    # the LEVEL_1 GT detected, the LEVEL_2 one missed: L1 AP 1, L2 AP 0.5
    res = W.evaluate([_frame(gt=[(a, "Vehicle", 3), (b, "Vehicle", 50)],
                             pred=[(b, "Vehicle", 0.9)])])
    assert _ap(res, level="LEVEL_1")[0] == pytest.approx(1.0, abs=1e-6)
    assert _ap(res, level="LEVEL_2")[0] == pytest.approx(0.5, abs=1e-6)
    # only LEVEL_2 GT, all detected: LEVEL_1 AP 1 (TPs count at every level)
    res = W.evaluate([_frame(gt=[(a, "Vehicle", 50, 2)], pred=[(a, "Vehicle", 0.9)])])
    assert _ap(res, level="LEVEL_1")[0] == pytest.approx(1.0, abs=1e-6)


def test_gt_without_points_is_dropped_and_its_detection_is_an_fp():
    a, b = _box(10.0), _box(20.0)
    # the 0-point GT's detection scores higher than the real TP: (R 0 above 0.5, then
    # P 0.5 at R 1) -> AP 0.5
    res = W.evaluate([_frame(gt=[(a, "Vehicle", 0), (b, "Vehicle", 50)],
                             pred=[(a, "Vehicle", 0.9), (b, "Vehicle", 0.5)])])
    assert _ap(res, level="LEVEL_2")[0] == pytest.approx(0.5, abs=1e-6)


# --------------------------------------------------------------------------- heading
def test_heading_accuracy_values():
    ha = W.heading_accuracy(np.array([math.pi, math.pi / 2, 2 * math.pi + 0.1, -3.1, 0.3]),
                            np.array([0.0, 0.0, 0.1, 3.1, 0.3]))
    want = [0.0, 0.5, 1.0, 1 - (2 * math.pi - 6.2) / math.pi, 1.0]
    assert ha.dtype == np.float32
    assert ha.tolist() == pytest.approx(want, abs=1e-6)


def test_aph_weights_tps_by_heading_accuracy():
    g = _box(10.0, l=2.0, w=2.0)  # square: turning it by pi / 2 keeps IoU 1
    for heading, aph in ((math.pi, 0.0), (math.pi / 2, 0.5), (2 * math.pi, 1.0)):
        p = _box(10.0, l=2.0, w=2.0, heading=heading)
        res = W.evaluate([_frame(gt=[(g, "Vehicle", 50)], pred=[(p, "Vehicle", 0.9)])])
        assert _ap(res) == pytest.approx((1.0, aph), abs=1e-6)


# --------------------------------------------------------------------------- frames
def test_frames_are_independent_and_empty_frames_count_for_nothing():
    g = _box(10.0)
    one = [_frame(gt=[(g, "Vehicle", 50)], pred=[(g, "Vehicle", 0.9)], fid="a"),
           _frame(pred=[(g, "Vehicle", 0.95)], fid="b")]  # same box, another frame: FP
    res = W.evaluate(one + [{"frame_id": "c"}, _frame(fid="d")])
    assert _ap(res)[0] == pytest.approx(0.5, abs=1e-6)
    assert max_difference(res, W.evaluate(one)) == 0.0
    # GT only / predictions only: 0, no errors
    assert _ap(W.evaluate([_frame(gt=[(g, "Vehicle", 50)])])) == (0.0, 0.0)
    assert _ap(W.evaluate([_frame(pred=[(g, "Vehicle", 0.5)])])) == (0.0, 0.0)


def test_scores_outside_zero_one():
    g = _box(10.0)
    # a score > 1 counts at every cutoff (1.0 included); a score < 0 never
    res = W.evaluate([_frame(gt=[(g, "Vehicle", 50)], pred=[(g, "Vehicle", 1.5)])])
    assert _ap(res)[0] == pytest.approx(1.0, abs=1e-6)
    res = W.evaluate([_frame(gt=[(g, "Vehicle", 50)],
                             pred=[(g, "Vehicle", 0.5), (_box(30.0), "Vehicle", -0.1)])])
    assert _ap(res)[0] == pytest.approx(1.0, abs=1e-6)


def test_make_frame_and_validate_frame_round_trip():
    f = W.make_frame("x", gt_boxes=np.array([_box(10.0)]), gt_classes=["Cyclist"],
                     gt_num_points=np.array([7]), pred_boxes=[_box(10.1)],
                     pred_scores=np.array([0.7]), pred_classes=["Cyclist"])
    assert json.loads(json.dumps(f)) == f and f["gt_difficulty"] == [0]
    v = W.validate_frame(f, 3)
    assert v["gt_boxes"].dtype == np.float32 and v["gt_boxes"].shape == (1, 7)
    assert v["gt_classes"].tolist() == [2] and v["pred_scores"].dtype == np.float32
    assert W.make_frame("empty") == {"frame_id": "empty"}
    as_arrays = {k: (np.asarray(v) if isinstance(v, list) else v) for k, v in f.items()}
    assert max_difference(W.evaluate([as_arrays]), W.evaluate([f])) == 0.0
    assert _ap(W.evaluate([f]), "Cyclist", "iou_0.5")[0] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("patch, key", [
    ({"gt_boxes": [[1, 2, 3, 4, 5, 6]]}, "gt_boxes"),
    ({"gt_boxes": [[1, 2, 3, 4, 5, float("nan"), 0]]}, "gt_boxes"),
    ({"pred_boxes": [[1, 2, 3, 4, 5, 6, float("inf")]]}, "pred_boxes"),
    ({"gt_classes": ["Truck"]}, "gt_classes"),
    ({"gt_boxes": [[1, 2, 3, 4, -5, 6, 0]]}, "gt_boxes"),
    ({"pred_scores": [0.5, 0.6]}, "pred_scores"),
    ({"gt_num_points": [3, 4]}, "gt_num_points"),
    ({"gt_num_points": [-1]}, "gt_num_points"),
    ({"gt_difficulty": [3]}, "gt_difficulty"),
    ({"pred_scores": [float("nan")]}, "pred_scores"),
    ({"pred_boxes": [[1, 2, 3, 4, 5, 6, 1e39]]}, "pred_boxes"),
    ({"gt_box": []}, "gt_box"),
])
def test_bad_input_names_the_frame_and_the_key(patch, key):
    good = _frame(gt=[(_box(10.0), "Vehicle", 50)], pred=[(_box(10.0), "Vehicle", 0.5)],
                  fid="seg_7")
    frames = [_frame(fid="first"), {**good, **patch}]
    with pytest.raises(W.WaymoFormatError) as info:
        W.evaluate(frames)
    msg = str(info.value)
    assert "frame 1" in msg and "'seg_7'" in msg and key in msg


def test_bad_input_missing_points_and_duplicate_ids():
    good = _frame(gt=[(_box(10.0), "Vehicle", 50)], fid="a")
    no_points = {k: v for k, v in good.items() if k != "gt_num_points"}
    with pytest.raises(W.WaymoFormatError, match=r"frame 0 .*gt_num_points: missing"):
        W.evaluate([no_points])
    with pytest.raises(W.WaymoFormatError, match=r"frame 1 .*'a'.*frame_id"):
        W.evaluate([good, dict(good)])
    with pytest.raises(W.WaymoFormatError, match="list of frame dicts"):
        W.evaluate({"frames": []})


# --------------------------------------------------------------------------- CLI
def test_cli_prints_the_table_and_writes_json(tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["eval-waymo", str(DATA / "waymo_public.json.gz"), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Vehicle (IoU = 0.7)" in text and "Vehicle (IoU = 0.5)" in text
    assert text.index("Vehicle") < text.index("Pedestrian") < text.index("Cyclist")
    assert "Overall" in text and "50m-inf" in text and "LEVEL_2" in text
    ref = json.loads((DATA / "waymo_public.official.json").read_text())["metrics"]
    l1 = ref["Vehicle"]["iou_0.7"]["LEVEL_1"]["ALL"]
    assert f"{100 * l1['AP']:.2f} / {100 * l1['APH']:.2f}" in text
    assert max_difference(json.loads(out.read_text()), ref) <= 1e-6


def test_cli_bad_input_is_an_error_without_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"frames": [_frame(gt=[(_box(1.0), "Truck", 5)], fid="q")]}))
    assert main(["eval-waymo", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "eval-waymo: error:" in err and "'q'" in err and "gt_classes" in err
    assert "Traceback" not in err
    assert main(["eval-waymo", str(tmp_path / "missing.json")]) == 1
    assert "no such file" in capsys.readouterr().err


# --------------------------------------------------------------------------- bench / op
def test_generated_frames_are_valid_and_the_bench_row_runs():
    frames = make_waymo_frames(30, seed=3, edge_cases=True)
    assert frames == make_waymo_frames(30, seed=3, edge_cases=True)
    for i, f in enumerate(frames):
        W.validate_frame(f, i)
    crowd = make_crowded_frames(20, seed=5)
    assert crowd == make_crowded_frames(20, seed=5)
    copies = 0
    for i, f in enumerate(crowd):
        W.validate_frame(f, i)
        boxes = [tuple(b[:6]) for b in f.get("pred_boxes", [])]
        copies += len(boxes) - len(set(boxes))
    assert copies > 0
    (row,) = rows(quick=True)
    assert row.op == "eval_waymo" and row.values["ours"] > 0
    if not official_available():
        assert "not installed" in row.note


@pytest.mark.skipif(not official_available(), reason="waymo_open_dataset is not installed")
def test_matches_the_official_op_on_generated_frames():
    res = compare(num_sets=4, frames_per_set=40, seed=77, verbose=False)
    assert max(d for _, _, d in res) <= 1e-6


@pytest.mark.skipif(not official_available(), reason="waymo_open_dataset is not installed")
def test_matches_the_official_op_on_crowded_frames_with_exact_copies():
    res = compare(num_sets=3, frames_per_set=30, seed=34, verbose=False, crowded=0.3)
    assert max(d for _, _, d in res) == 0.0
