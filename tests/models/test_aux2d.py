"""The optional 2D auxiliary head: layers and parameter counts, anchors, box coder, ATSS
assignment, losses on hand-made cases, batching, learning, and the detector with it on."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import make_batch, select, tiny_config

from mononerd.config import Aux2DConfig, load_config
from mononerd.geometry import Camera
from mononerd.models import MonoNeRD, count_parameters
from mononerd.models.aux2d import (
    FPN,
    Aux2DHead,
    DeltaXYWHCoder,
    atss_assign,
    centerness_target,
    giou_aligned,
    level_anchors,
    project_centres,
)

TINY_AUX = Aux2DConfig(branch=(32, 32), fpn_channels=32, num_levels=3, stacked_convs=1,
                       feat_channels=32, anchor_scale=4.0)


def _n(module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_kitti_parameter_counts_match_the_authors():
    """rpnconv 627,008 and FPN 186,752 (reference notes); ATSSAdvHead with
    reg_class_agnostic False and 3 classes: 2 x 4 x (64 * 64 * 9 + 2 * 64) towers +
    cls (64 * 3 * 9 + 3) + reg (64 * 12 * 9 + 12) + centerness (64 * 9 + 1) + 5 scales."""
    head = Aux2DHead(Aux2DConfig(), 3, 512)
    assert _n(head.branch) == 627_008
    assert _n(head.fpn) == 186_752
    assert _n(head.head) == 2 * 4 * (64 * 64 * 9 + 2 * 64) + 1731 + 6924 + 577 + 5 == 305_173


def test_off_by_default_and_counted_when_on():
    cfg = tiny_config()
    assert cfg.model.loss.aux_2d == 0.0 and load_config("kitti").model.loss.aux_2d == 0.0
    torch.manual_seed(0)
    assert MonoNeRD(cfg).aux_2d is None and "aux_2d" not in count_parameters(MonoNeRD(cfg))
    on = MonoNeRD(tiny_config(**{"model.loss.aux_2d": 1.0}))
    counts = count_parameters(on)
    assert counts["aux_2d"] == _n(on.aux_2d) > 0
    assert counts["total"] == sum(p.numel() for p in on.parameters())


def test_fpn_levels_halve_with_ceil():
    fpn = FPN(8, 16, 4)
    levels = fpn(torch.randn(2, 8, 13, 40))
    assert [tuple(x.shape) for x in levels] == [(2, 16, 13, 40), (2, 16, 7, 20),
                                                 (2, 16, 4, 10), (2, 16, 2, 5)]


def test_level_anchors_by_hand():
    a = level_anchors([(2, 3), (1, 2)], [4, 8], scale=2.0)
    assert a[0].shape == (6, 4) and a[1].shape == (2, 4)
    # level 0, pixel (i=1, j=2): centre (8, 4), side 8
    torch.testing.assert_close(a[0][1 * 3 + 2], torch.tensor([4.0, 0.0, 12.0, 8.0]))
    # level 1, pixel (0, 1): centre (8, 0), side 16
    torch.testing.assert_close(a[1][1], torch.tensor([0.0, -8.0, 16.0, 8.0]))


def test_box_coder_round_trip_and_clamps():
    coder = DeltaXYWHCoder((0.1, 0.1, 0.2, 0.2))
    g = torch.Generator().manual_seed(0)
    anchors = torch.rand(50, 2, generator=g) * 100
    anchors = torch.cat([anchors, anchors + 5 + torch.rand(50, 2, generator=g) * 50], 1)
    boxes = torch.rand(50, 2, generator=g) * 100
    boxes = torch.cat([boxes, boxes + 1 + torch.rand(50, 2, generator=g) * 80], 1)
    d = coder.encode(anchors.double(), boxes.double())
    torch.testing.assert_close(coder.decode(anchors.double(), d), boxes.double())
    # by hand: anchor (0, 0, 10, 10), box (5, 0, 25, 10): dx = 1 / 0.1, dw = log 2 / 0.2
    d = coder.encode(torch.tensor([[0.0, 0, 10, 10]]), torch.tensor([[5.0, 0, 25, 10]]))
    torch.testing.assert_close(d, torch.tensor([[10.0, 0.0, math.log(2) / 0.2, 0.0]]))
    # huge log-size deltas are clamped to |log(16 / 1000)|, and max_shape clips
    big = coder.decode(torch.tensor([[0.0, 0, 10, 10]]), torch.tensor([[0.0, 0, 100, 0]]))
    torch.testing.assert_close(big[0, 2] - big[0, 0], torch.tensor(10 * 1000 / 16.0))
    clipped = coder.decode(torch.tensor([[0.0, 0, 10, 10]]), torch.tensor([[0.0, 0, 100, 0]]),
                           max_shape=(8, 20))
    assert clipped[0].tolist() == [0.0, 0.0, 20.0, 8.0]


def test_giou_and_centerness_by_hand():
    a = torch.tensor([[0.0, 0, 2, 2], [0.0, 0, 2, 2], [0.0, 0, 1, 1]])
    b = torch.tensor([[0.0, 0, 2, 2], [1.0, 1, 3, 3], [2.0, 0, 3, 1]])
    # identical: 1; overlap 1 / union 7, hull 9: 1/7 - 2/9; disjoint: 0 - (3 - 2) / 3
    want = torch.tensor([1.0, 1 / 7 - 2 / 9, -1 / 3])
    torch.testing.assert_close(giou_aligned(a, b), want)
    # centre of the anchor (2, 1) in the box (0, 0, 8, 4): l, r = 2, 6; t, b = 1, 3
    c = centerness_target(torch.tensor([[1.0, 0, 3, 2]]), torch.tensor([[0.0, 0, 8, 4]]))
    torch.testing.assert_close(c, torch.tensor([math.sqrt(2 / 6 * 1 / 3)]))


def test_project_centres():
    P2 = torch.tensor([[100.0, 0, 50, 0], [0, 100.0, 40, 0], [0, 0, 1, 0]])
    boxes = torch.tensor([[1.0, 1.0, 10.0, 2.0, 1.0, 1.0, 0.0],    # centre (1, 0, 10)
                          [0.0, 1.0, 0.05, 2.0, 1.0, 1.0, 0.0]])   # behind the near limit
    fallback = torch.tensor([[0.0, 0.0], [7.0, 8.0]])
    torch.testing.assert_close(project_centres(boxes, P2, fallback),
                               torch.tensor([[60.0, 40.0], [7.0, 8.0]]))


def _atss_by_loops(anchors, counts, gts, points, topk):
    """The ATSS definition written with Python loops (one GT at a time)."""
    A = anchors.shape[0]
    best = [(-1.0, -1)] * A
    centres = [((a[0] + a[2]) / 2, (a[1] + a[3]) / 2) for a in anchors.tolist()]

    def iou(a, g):
        iw = max(0.0, min(a[2], g[2]) - max(a[0], g[0]))
        ih = max(0.0, min(a[3], g[3]) - max(a[1], g[1]))
        inter = iw * ih
        return inter / max((a[2] - a[0]) * (a[3] - a[1]) + (g[2] - g[0]) * (g[3] - g[1])
                           - inter, 1e-6)

    for n, (g, p) in enumerate(zip(gts.tolist(), points.tolist())):
        cand, start = [], 0
        for cnt in counts:
            d = sorted(range(start, start + cnt),
                       key=lambda i: (centres[i][0] - p[0]) ** 2 + (centres[i][1] - p[1]) ** 2)
            cand += d[:topk]
            start += cnt
        ious = [iou(anchors[i].tolist(), g) for i in cand]
        mean = sum(ious) / len(ious)
        std = math.sqrt(sum((x - mean) ** 2 for x in ious) / (len(ious) - 1))
        for i, v in zip(cand, ious):
            cx, cy = centres[i]
            inside = min(cx - g[0], cy - g[1], g[2] - cx, g[3] - cy) > 0.01
            if v >= mean + std and inside and v > best[i][0]:
                best[i] = (v, n)
    return torch.tensor([b[1] for b in best])


def test_atss_assign_matches_its_definition():
    sizes, strides = [(12, 20), (6, 10), (3, 5)], [4, 8, 16]
    anchors = torch.cat(level_anchors(sizes, strides, 4.0)).double()
    counts = [h * w for h, w in sizes]
    g = torch.Generator().manual_seed(1)
    for trial in range(5):
        n = 1 + trial
        xy = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([60.0, 30.0])
        wh = 6 + torch.rand(n, 2, generator=g, dtype=torch.float64) * 30
        gts = torch.cat([xy, xy + wh], 1)
        points = xy + wh * torch.rand(n, 2, generator=g, dtype=torch.float64)
        got = atss_assign(anchors, counts, gts, points, topk=9)
        want = _atss_by_loops(anchors, counts, gts, points, 9)
        assert torch.equal(got, want), trial
        assert (got >= 0).any()
    assert (atss_assign(anchors, counts, gts[:0], points[:0]) == -1).all()


def _fake_outputs(head, B, size, value=0.0):
    """Constant head outputs of one level set ``value`` everywhere."""
    C = head.num_classes
    h, w = size
    out = {"cls": [torch.full((B, C, h, w), value, requires_grad=True)],
           "box": [torch.zeros(B, 4 * C, h, w, requires_grad=True)],
           "centerness": [torch.zeros(B, 1, h, w, requires_grad=True)],
           "anchors": level_anchors([size], [4], head.cfg.anchor_scale)}
    return out


def _gt_batch(boxes, classes):
    B, N = len(boxes), max(len(b) for b in boxes)
    gt = torch.zeros(B, N, 4)
    cl = torch.zeros(B, N, dtype=torch.long)
    for b, (bx, c) in enumerate(zip(boxes, classes)):
        if bx:
            gt[b, : len(bx)] = torch.tensor(bx)
            cl[b, : len(c)] = torch.tensor(c)
    return {"gt_boxes_2d": gt, "gt_classes": cl, "gt_boxes_cam": torch.zeros(B, N, 7),
            "camera": Camera(torch.eye(3, 4).expand(B, 3, 4))}


def test_loss_values_by_hand():
    """Zero deltas, zero logits for every class and centerness: the loss terms follow
    from the assignment (tested above) and the element-wise formulas."""
    cfg = Aux2DConfig(num_levels=1, anchor_scale=4.0, use_3d_center=False, cls_weight=1.0,
                      bbox_weight=2.0, centerness_weight=1.0, targets="label")
    head = Aux2DHead(cfg, 2, 8, sync_normalizer=False)
    out = _fake_outputs(head, 1, (8, 12))
    batch = _gt_batch([[[10.0, 6.0, 30.0, 22.0]]], [[2]])
    total, terms = head.loss(out, batch)
    anchors = out["anchors"][0]
    gt = batch["gt_boxes_2d"][0, :1]
    assigned = atss_assign(anchors, [anchors.shape[0]], gt, (gt[:, :2] + gt[:, 2:]) / 2)
    pos = assigned >= 0
    n = int(pos.sum())
    assert n >= 1 and terms["num_pos_2d"] == n
    # focal loss at p = 1/2: alpha 0.25 or 0.75, (1/2)^2, BCE log 2
    A, C = anchors.shape[0], 2
    cls_sum = (A * C - n) * 0.75 * 0.25 * math.log(2) + n * 0.25 * 0.25 * math.log(2)
    torch.testing.assert_close(terms["cls_2d"], torch.tensor(cls_sum / n))
    ct = centerness_target(anchors[pos], gt.expand(n, 4))
    giou = giou_aligned(anchors[pos], gt.expand(n, 4))
    torch.testing.assert_close(terms["bbox_2d"], 2.0 * (ct * (1 - giou)).sum() / ct.sum())
    bce = (math.log(2) - 0.0 * ct).sum()  # BCE(0, c) = log 2 for any target c
    torch.testing.assert_close(terms["centerness_2d"], bce / n)
    torch.testing.assert_close(total.detach(), sum(terms[k] for k in
                                                   ("cls_2d", "bbox_2d", "centerness_2d")))
    total.backward()
    assert out["box"][0].grad.abs().sum() > 0 and out["centerness"][0].grad.abs().sum() > 0
    # only the GT class's deltas get a gradient (delta k of class c in channel 2 k + c)
    g = out["box"][0].grad[0].reshape(4, 2, -1)
    assert g[:, 0].abs().sum() == 0 and g[:, 1].abs().sum() > 0


def test_no_ground_truth_gives_a_background_loss():
    head = Aux2DHead(Aux2DConfig(num_levels=1, anchor_scale=4.0, targets="label"), 1, 8,
                     sync_normalizer=False)
    out = _fake_outputs(head, 1, (4, 4), value=-2.0)
    total, terms = head.loss(out, _gt_batch([[]], [[]]))
    assert terms["num_pos_2d"] == 0 and terms["bbox_2d"] == 0 and terms["centerness_2d"] == 0
    assert torch.isfinite(total) and float(terms["cls_2d"]) > 0
    total.backward()


def test_batch_of_two_shares_the_normaliser():
    """Sums over frames over the mean positive count (the authors' multi-GPU
    normaliser): 2 B P_mean cls(B=2) = P_1 cls_1 + P_2 cls_2, for each term."""
    cfg = Aux2DConfig(num_levels=2, anchor_scale=4.0, use_3d_center=False, targets="label")
    torch.manual_seed(0)
    head = Aux2DHead(cfg, 2, 8, sync_normalizer=False).eval()
    context = torch.randn(2, 8, 10, 14)
    batch = _gt_batch([[[4.0, 4.0, 30.0, 20.0]], [[10.0, 2.0, 26.0, 34.0], [30, 8, 50, 30]]],
                      [[1], [2, 1]])
    two = head.loss(head(context), batch)[1]
    ones = [head.loss(head(context[i : i + 1]), select(batch, i))[1] for i in range(2)]
    P = [max(float(o["num_pos_2d"]), 1.0) for o in ones]
    torch.testing.assert_close(2 * 2 * two["cls_2d"] * (sum(P) / 2),
                               2 * (P[0] * ones[0]["cls_2d"] + P[1] * ones[1]["cls_2d"]))
    # eval: the same detections per frame
    with torch.no_grad():
        both = head.detect(head(context), (40, 56))
        single = [head.detect(head(context[i : i + 1]), (40, 56))[0] for i in range(2)]
    for a, b in zip(both, single):
        torch.testing.assert_close(a["boxes"], b["boxes"])
        torch.testing.assert_close(a["scores"], b["scores"])


def test_learns_boxes_on_fixed_features():
    """The head alone, trained on a fixed random context map, recovers its GT boxes
    after post-processing (IoU > 0.5 with the right class)."""
    torch.manual_seed(0)
    cfg = Aux2DConfig(branch=(32, 32), fpn_channels=32, num_levels=3, stacked_convs=1,
                      feat_channels=32, anchor_scale=4.0, use_3d_center=False,
                      score_threshold=0.3, targets="label")
    head = Aux2DHead(cfg, 2, 16, sync_normalizer=False)
    context = torch.randn(1, 16, 16, 24)
    gts = [[8.0, 12.0, 40.0, 44.0], [56.0, 20.0, 84.0, 60.0]]
    batch = _gt_batch([gts], [[1, 2]])
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    for _ in range(150):
        opt.zero_grad()
        head.loss(head(context), batch)[0].backward()
        opt.step()
    det = head.detect(head(context), (64, 96))[0]
    from mononerd.models.head import iou_aligned_bev

    iou = iou_aligned_bev(det["boxes"], torch.tensor(gts))
    for k, want_label in enumerate((0, 1)):
        best = iou[:, k].argmax()
        assert iou[best, k] > 0.5 and det["labels"][best] == want_label, (iou, det)


@pytest.mark.parametrize("use_3d_center", [True, False])
def test_detector_with_the_aux_head(tiny_data, use_3d_center, tmp_path):
    over = {"model.loss.aux_2d": 1.0, "model.aux_2d.branch": [32, 32],
            "model.aux_2d.fpn_channels": 32, "model.aux_2d.feat_channels": 32,
            "model.aux_2d.stacked_convs": 1, "model.aux_2d.num_levels": 3,
            "model.aux_2d.anchor_scale": 4.0, "model.aux_2d.use_3d_center": use_3d_center}
    cfg = tiny_config(**over)
    batch = make_batch(cfg, tiny_data)
    torch.manual_seed(0)
    model = MonoNeRD(cfg).train()
    out = model(batch)
    assert "aux_2d" in out["losses"] and float(out["losses"]["aux_2d"]) > 0
    torch.testing.assert_close(out["loss"].detach(), sum(out["losses"].values()))
    out["loss"].backward()
    for name in ("aux_2d.branch.0.weight", "aux_2d.head.atss_reg.weight",
                 "representation.backbone.resnet.stem.0.weight"):
        p = dict(model.named_parameters()).get(name)
        if p is not None:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    model.eval()
    with torch.no_grad():
        ev = model(batch)
    assert len(ev["detections_2d"]) == 2
    for det in ev["detections_2d"]:
        n = det["scores"].shape[0]
        assert det["boxes"].shape == (n, 4) and det["labels"].shape == (n,)
        assert (det["boxes"][:, 0] >= 0).all() and (det["boxes"][:, 2] <= 192).all()
    if use_3d_center:
        from mononerd.engine.pictures import save_frame_pictures

        ev["detections_2d"][0] = {"boxes": torch.tensor([[10.0, 5.0, 60.0, 40.0]]),
                                  "scores": torch.tensor([0.9]), "labels": torch.tensor([0])}
        pics = save_frame_pictures(tmp_path, "000000", batch, ev, cfg)
        assert {"boxes", "boxes_2d", "bev"} <= set(pics)
