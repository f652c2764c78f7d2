"""Anchor head: anchors, assignment, box coder, losses, post-processing, feature
imitation."""

import math

import numpy as np
import pytest
import torch

from mononerd.config import AnchorConfig, HeadConfig, LossConfig, ModelConfig, VoxelConfig
from mononerd.geometry import (
    iou_3d_lidar,
)
from mononerd.models.detection_losses import direction_targets, sigmoid_focal_loss, smooth_l1
from mononerd.models.head import (
    AnchorHead,
    ResidualCoder,
    aligned_bev_boxes,
    assign_targets,
    generate_anchors,
    iou_aligned_bev,
)
from mononerd.models.imitation import FeatureImitation, inbox_mask

pytestmark = pytest.mark.usefixtures("one_thread")


CAR = AnchorConfig("Car", (3.9, 1.6, 1.56), (0.0, 1.57), -1.78, 0.6, 0.45)
PED = AnchorConfig("Pedestrian", (0.8, 0.6, 1.73), (0.0, 1.57), -0.6, 0.5, 0.35)
CYC = AnchorConfig("Cyclist", (1.76, 0.6, 1.73), (0.0, 1.57), -0.6, 0.5, 0.35)
# KITTI-like P2 (frame 000000)
P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728],
               [0.0, 721.5377, 172.854, 0.2163791],
               [0.0, 0.0, 1.0, 0.002745884]])


def _count(m):
    return sum(p.numel() for p in m.parameters() if p.requires_grad)


def _head(anchors=(CAR, PED, CYC), grid=(9, 11), x=(0.0, 20.0), y=(-8.0, 8.0), channels=64,
          **head_kw):
    vox = VoxelConfig(x=x, y=y, z=(-3.0, 1.0))
    model = ModelConfig(voxel=vox, head=HeadConfig(anchors=list(anchors), **head_kw),
                        loss=LossConfig())
    return AnchorHead.from_config(model, channels, grid)


def _zero_preds(head, B=1):
    A, C = head.anchors.shape[0], head.num_classes
    return {"cls_logits": torch.full((B, A, C), -20.0), "box_deltas": torch.zeros(B, A, 7),
            "dir_logits": torch.zeros(B, A, head.cfg.num_dir_bins)}


# ----------------------------------------------------------------- sizes and anchors


def test_parameter_count_kitti():
    head = AnchorHead.from_config(ModelConfig(), 64, (304, 288))
    assert _count(head) == 183_368
    names = dict(head.named_parameters())
    assert {"conv_cls.weight", "conv_box.bias", "conv_dir_cls.weight",
            "rpn3d_cls_convs.1.0.0.weight", "rpn3d_bbox_convs.0.0.1.bias"} <= set(names)
    assert head.conv_cls.out_channels == 18 and head.conv_box.out_channels == 42
    assert head.conv_dir_cls.out_channels == 12 and head.conv_dir_cls.kernel_size == (1, 1)
    assert head.rpn3d_cls_convs[0][0][0].bias is None
    torch.testing.assert_close(head.conv_cls.bias, torch.full((18,), -math.log(99.0)))


def test_anchors_kitti_grid():
    vox = VoxelConfig()
    grid = generate_anchors([CAR, PED, CYC], vox.x, vox.y, (304, 288))
    assert grid.shape == (304, 288, 3, 2, 7) and grid[..., 0].numel() == 525_312
    torch.testing.assert_close(grid[0, 0, 0, 0], torch.tensor([2.0, -30.4, -1.78 + 0.78, 3.9, 1.6,
                                                               1.56, 0.0]))
    torch.testing.assert_close(grid[-1, -1, 2, 1, :2], torch.tensor([59.6, 30.4]))
    step = (59.6 - 2.0) / 287
    torch.testing.assert_close(grid[0, 1, 0, 0, 0] - grid[0, 0, 0, 0, 0], torch.tensor(step))
    torch.testing.assert_close(grid[:, :, 1, :, 2], torch.full((304, 288, 2), -0.6 + 1.73 / 2))
    torch.testing.assert_close(grid[5, 7, 2, :, 6], torch.tensor([0.0, 1.57]))


def test_output_channel_order_matches_anchor_order():
    torch.manual_seed(0)
    head = _head(grid=(3, 4))
    f = torch.randn(1, 64, 3, 4)
    p = head(f)
    cls_map = head.conv_cls(head.rpn3d_cls_convs(f))[0]  # [NA*C, Y, X]
    box_map = head.conv_box(head.rpn3d_bbox_convs(f))[0]
    y, x, c, r, k = 2, 1, 1, 1, 2
    a = ((y * 4 + x) * 3 + c) * 2 + r
    torch.testing.assert_close(p["cls_logits"][0, a, k], cls_map[(c * 2 + r) * 3 + k, y, x])
    torch.testing.assert_close(p["box_deltas"][0, a], box_map[(c * 2 + r) * 7:(c * 2 + r + 1) * 7,
                                                              y, x])
    grid = generate_anchors([CAR, PED, CYC], (0.0, 20.0), (-8.0, 8.0), (3, 4))
    torch.testing.assert_close(head.anchors[a], grid[y, x, c, r])


# ----------------------------------------------------------------- box coder


def test_box_coder_round_trip_float64():
    g = torch.Generator().manual_seed(0)
    n = 1000
    anchors = torch.cat([torch.randn(n, 3, generator=g, dtype=torch.float64) * 10,
                         torch.rand(n, 3, generator=g, dtype=torch.float64) * 4 + 0.3,
                         (torch.rand(n, 1, generator=g, dtype=torch.float64) - 0.5) * 8], 1)
    boxes = torch.cat([anchors[:, :3] + torch.randn(n, 3, generator=g, dtype=torch.float64),
                       torch.rand(n, 3, generator=g, dtype=torch.float64) * 5 + 0.1,
                       (torch.rand(n, 1, generator=g, dtype=torch.float64) - 0.5) * 20], 1)
    codes = ResidualCoder.encode(boxes, anchors)
    assert codes.shape == (n, 7)
    assert (codes[:, 6] >= -math.pi).all() and (codes[:, 6] < math.pi).all()
    back = ResidualCoder.decode(codes, anchors)
    torch.testing.assert_close(back[:, :6], boxes[:, :6], atol=1e-9, rtol=0)
    dh = torch.remainder(back[:, 6] - boxes[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert dh.abs().max() < 1e-9
    # the definition
    diag = torch.sqrt(anchors[:, 3] ** 2 + anchors[:, 4] ** 2)
    torch.testing.assert_close(codes[:, 0], (boxes[:, 0] - anchors[:, 0]) / diag)
    torch.testing.assert_close(codes[:, 2], (boxes[:, 2] - anchors[:, 2]) / anchors[:, 5])
    torch.testing.assert_close(codes[:, 4], torch.log(boxes[:, 4] / anchors[:, 4]))


# ----------------------------------------------------------------- assignment


def _assign_reference(anchors, gt, cls, matched, unmatched):
    """Per frame, per class, loops: the AxisAlignedTargetAssigner rules written plainly."""
    L, C, R, _ = anchors.shape
    B = gt.shape[0]
    labels = np.full((B, L, C, R), -9)
    index = np.full((B, L, C, R), -9)
    for b in range(B):
        for c in range(C):
            a = anchors[:, c].reshape(-1, 7)
            sel = np.nonzero(cls[b].numpy() == c + 1)[0]
            lab = np.full(len(a), -1)
            idx = np.full(len(a), -1)
            if len(sel) == 0:
                lab[:] = 0
            else:
                iou = iou_aligned_bev(aligned_bev_boxes(a), aligned_bev_boxes(gt[b, sel])).numpy()
                amax, aarg = iou.max(1), iou.argmax(1)
                gmax = iou.max(0)
                gmax[gmax == 0] = -1
                forced = np.nonzero((iou == gmax[None]).any(1))[0]
                pos = amax >= matched[c]
                lab[pos] = c + 1
                lab[amax < unmatched[c]] = 0
                lab[forced] = c + 1
                fg = lab > 0
                idx[fg] = sel[aarg[fg]]
            labels[b, :, c] = lab.reshape(L, R)
            index[b, :, c] = idx.reshape(L, R)
    return labels.reshape(B, -1), index.reshape(B, -1)


def _assign(head, gt, cls):
    return head.assign(torch.as_tensor(gt, dtype=torch.float32), torch.as_tensor(cls))


def test_gt_exactly_on_an_anchor():
    head = _head(anchors=[CAR], grid=(5, 5), x=(0.0, 16.0), y=(-8.0, 8.0))  # 4 m spacing
    a = 2 * 5 * 2 + 2 * 2 + 0  # y=2, x=2, rotation 0 -> (8, 0)
    gt = head.anchors[a].clone()[None, None]
    t = _assign(head, gt, [[1]])
    lab = t["labels"][0]
    assert lab[a] == 1 and t["gt_index"][0, a] == 0
    torch.testing.assert_close(t["reg_targets"][0, a], torch.zeros(7), atol=1e-6, rtol=0)
    torch.testing.assert_close(t["gt_boxes"][0, a], gt[0, 0])
    # rotation 1.57 at the same place: IoU 1.6*1.6 / (2*3.9*1.6 - 1.6*1.6) = 0.26 -> bg
    assert lab[a + 1] == 0
    assert (lab > 0).sum() == 1 and (lab < 0).sum() == 0


def test_gt_between_anchors_forces_best_anchor_and_ignore_band():
    head = _head(anchors=[CAR], grid=(5, 5), x=(0.0, 16.0), y=(-8.0, 8.0))
    # a car 1.4 m in front of the anchor at (8, 0): IoU (3.9-1.4)/(3.9+1.4) = 0.4717 ->
    # below matched (0.6), above unmatched (0.45): the best anchor, forced positive; the
    # anchor at (12, 0) overlaps with IoU (3.9-2.6)/(3.9+2.6) = 0.2 -> background
    gt = torch.tensor([[[9.4, 0.0, -1.0, 3.9, 1.6, 1.56, 0.0]]])
    lab = _assign(head, gt, [[1]])["labels"][0]
    a8, a12 = 2 * 10 + 2 * 2, 2 * 10 + 3 * 2
    assert lab[a8] == 1 and lab[a12] == 0 and (lab > 0).sum() == 1
    # a second, identical-size GT at 10.6: IoU 0.4717 with the anchor at 12 (forced), and
    # 0.2 with the one at 8; now the anchor at 8 stays forced by the first GT
    gt2 = torch.tensor([[[9.4, 0.0, -1.0, 3.9, 1.6, 1.56, 0.0],
                         [13.4, 0.0, -1.0, 3.9, 1.6, 1.56, 0.0]]])
    t = _assign(head, gt2, [[1, 1]])
    assert t["labels"][0, a8] == 1 and t["labels"][0, a12] == 1
    assert t["gt_index"][0, a8] == 0 and t["gt_index"][0, a12] == 1
    # the ignore band: anchors 0.5 m off -> IoU 3.4/4.4 = 0.77 (pos); with matched 0.8
    # it is not positive by threshold, but forced (the best); make a tie-free band case:
    car = AnchorConfig("Car", (3.9, 1.6, 1.56), (0.0,), -1.78, 0.8, 0.45)
    head1 = _head(anchors=[car], grid=(1, 3), x=(0.0, 1.0), y=(0.0, 0.0))  # x = 0, .5, 1
    gt3 = torch.tensor([[[0.5, 0.0, -1.0, 3.9, 1.6, 1.56, 0.0]]])
    lab = _assign(head1, gt3, [[1]])["labels"][0]
    assert lab.tolist() == [-1, 1, -1]  # IoU 0.77 at x=0 and x=1: between 0.45 and 0.8


def test_ties_force_all_best_anchors():
    car = AnchorConfig("Car", (3.9, 1.6, 1.56), (0.0,), -1.78, 0.9, 0.45)
    head = _head(anchors=[car], grid=(1, 3), x=(0.0, 2.0), y=(0.0, 0.0))  # x = 0, 1, 2
    gt = torch.tensor([[[0.5, 0.0, -1.0, 3.9, 1.6, 1.56, 0.0]]])  # IoU 0.77 with x=0 and 1
    lab = _assign(head, gt, [[1]])["labels"][0]
    assert lab.tolist() == [1, 1, 0]


def test_two_classes_and_padding():
    head = _head(anchors=[CAR, PED], grid=(5, 5), x=(0.0, 16.0), y=(-8.0, 8.0))
    car_at = head.anchors[(2 * 5 + 2) * 4 + 0].clone()  # class 0 rotation 0 at (8, 0)
    ped_at = head.anchors[(1 * 5 + 1) * 4 + 2].clone()  # class 1 rotation 0 at (4, -4)
    gt = torch.stack([car_at, ped_at, torch.zeros(7)])[None]
    t = _assign(head, gt, [[1, 2, 0]])
    lab = t["labels"][0].view(5, 5, 2, 2)
    assert lab[2, 2, 0, 0] == 1 and lab[1, 1, 1, 0] == 2
    assert (lab[..., 0, :] == 2).sum() == 0 and (lab[..., 1, :] == 1).sum() == 0
    # the rotated pedestrian anchor: IoU 0.6 * 0.6 / (2 * 0.48 - 0.36) = 0.6 >= 0.5
    assert lab[1, 1, 1, 1] == 2 and (lab > 0).sum() == 3
    # the padding row changes nothing
    t2 = _assign(head, gt[:, :2], [[1, 2]])
    torch.testing.assert_close(t["labels"], t2["labels"])
    torch.testing.assert_close(t["reg_targets"], t2["reg_targets"])
    # no GT at all: all background
    t0 = _assign(head, torch.zeros(1, 0, 7), torch.zeros(1, 0, dtype=torch.long))
    assert (t0["labels"] == 0).all() and (t0["gt_index"] == -1).all()


def test_assignment_matches_reference_random_batch():
    g = torch.Generator().manual_seed(1)
    head = _head(grid=(9, 11), x=(0.0, 20.0), y=(-8.0, 8.0))
    B, N = 2, 7
    gt = torch.zeros(B, N, 7)
    gt[..., 0] = torch.rand(B, N, generator=g) * 20
    gt[..., 1] = torch.rand(B, N, generator=g) * 16 - 8
    gt[..., 3:6] = torch.rand(B, N, 3, generator=g) * 3 + 0.5
    gt[..., 6] = torch.rand(B, N, generator=g) * 6 - 3
    cls = torch.randint(1, 4, (B, N), generator=g)
    cls[1, 4:] = 0  # frame 1 has 4 GT
    gt[1, 4:] = 0
    t = _assign(head, gt, cls)
    anchors = head.anchors.view(-1, 3, 2, 7)
    labels, index = _assign_reference(anchors, gt, cls, [0.6, 0.5, 0.5], [0.45, 0.35, 0.35])
    np.testing.assert_array_equal(t["labels"].numpy(), labels)
    np.testing.assert_array_equal(t["gt_index"].numpy(), index)
    assert (t["labels"] > 0).sum() >= 4
    # a batch of 2 equals two batches of 1
    for b in range(B):
        tb = _assign(head, gt[b : b + 1], cls[b : b + 1])
        for k in ("labels", "reg_targets", "gt_boxes", "gt_index"):
            torch.testing.assert_close(tb[k][0], t[k][b])


def test_assign_targets_function_layout():
    anchors = generate_anchors([CAR, PED], (0.0, 4.0), (0.0, 0.0), (1, 2)).view(2, 2, 2, 7)
    gt = anchors[1, 1, 0][None, None]
    t = assign_targets(anchors, gt, torch.tensor([[2]]), [0.6, 0.5], [0.45, 0.35])
    assert t["labels"].shape == (1, 8) and t["labels"][0].tolist().index(2) == 6


# ----------------------------------------------------------------- losses


def test_elementwise_losses_by_hand():
    x = torch.tensor([0.3, -1.2, 2.0])
    p = torch.sigmoid(x)
    fl1 = sigmoid_focal_loss(x, torch.ones(3), 0.25, 2.0)
    torch.testing.assert_close(fl1, 0.25 * (1 - p) ** 2 * -torch.log(p))
    fl0 = sigmoid_focal_loss(x, torch.zeros(3), 0.25, 2.0)
    torch.testing.assert_close(fl0, 0.75 * p ** 2 * -torch.log(1 - p))
    d = torch.tensor([0.05, -0.05, 0.5, -2.0])
    b = 1 / 9
    torch.testing.assert_close(smooth_l1(d, b), torch.tensor([0.5 * 0.0025 * 9, 0.5 * 0.0025 * 9,
                                                               0.5 - b / 2, 2.0 - b / 2]))
    h = torch.tensor([0.0, 1.0, -1.0, 3.0, math.pi / 4 + 0.01])
    assert direction_targets(h, 0.78539, 2).tolist() == [1, 0, 1, 0, 0]


def test_loss_one_anchor_by_hand():
    car = AnchorConfig("Car", (4.0, 2.0, 1.5), (0.0,), -1.75, 0.6, 0.45)
    # a 1 x 1 grid: the anchor sits at the range's lower corner (10, 0); the range keeps
    # the GT (corners inside it)
    head = _head(anchors=[car], grid=(1, 1), x=(10.0, 14.0), y=(0.0, 4.0))
    anchor = head.anchors[0]  # (10, 0, -1, 4, 2, 1.5, 0)
    gt = torch.tensor([[[11.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0]]])  # IoU 3/5 -> positive
    preds = {"cls_logits": torch.tensor([[[0.5]]]), "box_deltas": torch.zeros(1, 1, 7),
             "dir_logits": torch.tensor([[[0.2, -0.1]]])}
    total, terms = head.loss(preds, gt, torch.tensor([[1]]))
    assert terms["num_pos"] == 1
    p = torch.sigmoid(torch.tensor(0.5))
    cls = 0.25 * (1 - p) ** 2 * -torch.log(p) / (1 + 10)
    torch.testing.assert_close(terms["cls"], 1.0 * cls)
    target = ResidualCoder.encode(gt[0, 0], anchor)
    tx = 1.0 / math.sqrt(20.0)
    torch.testing.assert_close(target, torch.tensor([tx, 0, 0, 0, 0, 0, 0]))
    loc = (tx - 1 / 18) / 10  # smooth-L1 beyond beta = 1/9, angle sin(0) - sin(0) = 0
    torch.testing.assert_close(terms["loc"], torch.tensor(0.5 * loc))
    ce = -torch.log_softmax(torch.tensor([0.2, -0.1]), 0)[1]  # heading 0 -> bin 1
    torch.testing.assert_close(terms["dir"], 0.2 * ce / 10)
    torch.testing.assert_close(terms["iou"], torch.tensor(1.0 * (1 - 3 / 5) / 10), atol=1e-6,
                               rtol=1e-5)
    torch.testing.assert_close(total, terms["cls"] + terms["loc"] + terms["dir"] + terms["iou"])


def test_loss_drops_gt_outside_range_and_weight_zero():
    head = _head(anchors=[CAR], grid=(5, 5), x=(0.0, 16.0), y=(-8.0, 8.0))
    preds = _zero_preds(head)
    far = torch.tensor([[[40.0, 0.0, -1.0, 3.9, 1.6, 1.56, 0.0]]])  # no corner inside
    _, terms = head.loss(preds, far, torch.tensor([[1]]))
    assert terms["num_pos"] == 0 and terms["loc"] == 0 and terms["iou"] == 0
    edge = torch.tensor([[[17.5, 0.0, -1.0, 3.9, 1.6, 1.56, 0.0]]])  # one end inside
    _, terms = head.loss(preds, edge, torch.tensor([[1]]))
    assert terms["num_pos"] >= 1
    head.weights.update(iou=0.0, dir=0.0)
    total, terms = head.loss(preds, edge, torch.tensor([[1]]))
    assert terms["iou"] == 0 and terms["dir"] == 0
    torch.testing.assert_close(total, terms["cls"] + terms["loc"])


def test_loss_without_gt():
    torch.manual_seed(0)
    head = _head(grid=(5, 6))
    preds = head(torch.randn(2, 64, 5, 6))
    total, terms = head.loss(preds, torch.zeros(2, 0, 7), torch.zeros(2, 0, dtype=torch.long))
    assert terms["num_pos"] == 0 and terms["loc"] == 0 and terms["iou"] == 0
    assert torch.isfinite(total) and total > 0
    total.backward()


def _random_case(seed=0):
    torch.manual_seed(seed)
    head = _head(grid=(9, 11))
    f = torch.randn(2, 64, 9, 11)
    gt = torch.tensor([[[10., 0., -1.0, 3.9, 1.6, 1.56, 0.3], [5., 3., -0.6, 0.8, 0.6, 1.73, 1.0],
                        [15., -4., -0.6, 1.7, 0.6, 1.7, 2.0]],
                       [[12., -2., -1.0, 4.2, 1.7, 1.5, -1.2], [0, 0, 0, 0, 0, 0, 0],
                        [0, 0, 0, 0, 0, 0, 0]]])
    cls = torch.tensor([[1, 2, 3], [1, 0, 0]])
    return head, f, gt, cls


def test_batch_of_two_equals_two_batches_of_one():
    head, f, gt, cls = _random_case()
    with torch.no_grad():
        preds = head(f)
    _, t2 = head.loss(preds, gt, cls)
    one = [head.loss({k: v[b : b + 1] for k, v in preds.items()}, gt[b : b + 1], cls[b : b + 1])[1]
           for b in range(2)]
    p = [o["num_pos"] for o in one]
    assert p[0] != p[1]  # the normaliser matters
    pbar = (p[0] + p[1]) / 2
    torch.testing.assert_close(t2["num_pos"], pbar)
    # per-frame sums S_b recovered from the single-frame losses, then the shared normaliser
    s_cls = [o["cls"] * (q + 10) for o, q in zip(one, p)]
    torch.testing.assert_close(t2["cls"], (s_cls[0] + s_cls[1]) / (pbar + 10) / 2)
    for k in ("loc", "dir", "iou"):
        s = [o[k] * q.clamp(min=10) for o, q in zip(one, p)]
        torch.testing.assert_close(t2[k], (s[0] + s[1]) / pbar.clamp(min=10) / 2)
    # detections frame by frame
    d2 = head.detect(preds)
    for b in range(2):
        d1 = head.detect({k: v[b : b + 1] for k, v in preds.items()})[0]
        for k in ("boxes_lidar", "scores", "labels"):
            torch.testing.assert_close(d1[k], d2[b][k])


def test_loss_gradients_reach_all_outputs():
    head, f, gt, cls = _random_case()
    total, _ = head.loss(head(f), gt, cls)
    total.backward()
    for name in ("conv_cls", "conv_box", "conv_dir_cls"):
        assert getattr(head, name).weight.grad.abs().sum() > 0, name


# ----------------------------------------------------------------- post-processing


def test_decode_applies_direction_classifier():
    head = _head(anchors=[CAR], grid=(1, 1), x=(5.0, 5.0), y=(0.0, 0.0))
    g = torch.Generator().manual_seed(0)
    h = torch.rand(200, generator=g) * 2 * math.pi - math.pi
    bins = direction_targets(h, head.cfg.dir_offset, 2)
    flip = torch.randint(0, 2, (200,), generator=g) * math.pi  # the regressed angle mod pi
    preds = {"box_deltas": torch.zeros(200, 2, 7),
             "dir_logits": torch.nn.functional.one_hot(bins, 2).float()[:, None].expand(-1, 2, -1)}
    preds["box_deltas"][:, :, 6] = (h + flip)[:, None] - head.anchors[:, 6]
    out = head.decode(preds)[..., 6]
    err = torch.remainder(out - h[:, None] + math.pi, 2 * math.pi) - math.pi
    assert err.abs().max() < 1e-5


def test_detect_threshold_nms_per_class_and_limits():
    car = AnchorConfig("Car", (3.9, 1.6, 1.56), (0.0,), -1.78, 0.6, 0.45)
    ped = AnchorConfig("Pedestrian", (0.8, 0.6, 1.73), (0.0,), -0.6, 0.5, 0.35)
    head = _head(anchors=[car, ped], grid=(1, 3), x=(0.0, 16.0), y=(0.0, 0.0))  # x = 0, 8, 16
    preds = _zero_preds(head)
    # anchors: (x=0: car 0, ped 1), (x=8: car 2, ped 3), (x=16: car 4, ped 5)
    # move the car anchor at x=8 onto x=0.5 (overlaps the car anchor at 0: IoU 3.4/4.4)
    preds["box_deltas"][0, 2, 0] = -7.5 / math.hypot(3.9, 1.6)
    logit = lambda s: math.log(s / (1 - s))  # noqa: E731
    preds["cls_logits"][0, 0, 0] = logit(0.9)
    preds["cls_logits"][0, 2, 0] = logit(0.8)   # suppressed by anchor 0 in class 0
    preds["cls_logits"][0, 4, 0] = logit(0.05)  # below the score threshold
    preds["cls_logits"][0, 2, 1] = logit(0.7)   # class 1: kept (per-class NMS)
    preds["cls_logits"][0, 5, 1] = logit(0.6)
    preds["dir_logits"][..., 1] = 1.0  # heading 0 is bin 1
    d = head.detect(preds)[0]
    assert d["labels"].tolist() == [0, 1, 1]
    torch.testing.assert_close(d["scores"], torch.tensor([0.9, 0.7, 0.6]))
    # heading 0 with direction bin 1 decodes to 2 pi (OpenPCDet's convention)
    torch.testing.assert_close(d["boxes_lidar"][:, 6], torch.full((3,), 2 * math.pi))
    torch.testing.assert_close(d["boxes_lidar"][0, :6], head.anchors[0, :6])
    torch.testing.assert_close(d["boxes_lidar"][1, :2], torch.tensor([0.5, 0.0]))
    torch.testing.assert_close(d["boxes_lidar"][2, :6], head.anchors[5, :6])
    head.cfg.nms_post = 1
    assert head.detect(preds)[0]["scores"].tolist() == pytest.approx([0.9, 0.7])
    head.cfg.nms_post, head.cfg.nms_pre = 500, 1
    assert head.detect(preds)[0]["labels"].tolist() == [0, 1]
    head.cfg.score_threshold = 0.95
    assert head.detect(preds)[0]["boxes_lidar"].shape == (0, 7)


# ----------------------------------------------------------------- training


@pytest.mark.parametrize("seed", [0, 1])
def test_head_learns_one_box(seed):
    torch.manual_seed(seed)
    car = AnchorConfig("Car", (3.9, 1.6, 1.56), (0.0, 1.57), -1.78, 0.6, 0.45)
    head = _head(anchors=[car], grid=(9, 9), x=(0.0, 16.0), y=(-8.0, 8.0))
    feat = torch.randn(1, 64, 9, 9)
    gt = torch.tensor([[[7.3, 0.6, -0.9, 4.2, 1.7, 1.5, 0.4]]])
    cls = torch.tensor([[1]])
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        total, _ = head.loss(head(feat), gt, cls)
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append(total.item())
    assert losses[-1] < 0.3 * losses[0]
    head.eval()
    with torch.no_grad():
        det = head.detect(head(feat))[0]
    assert det["scores"].numel() >= 1 and det["labels"][0] == 0
    iou = iou_3d_lidar(det["boxes_lidar"][:1].double().numpy(), gt[0].double().numpy())[0, 0]
    assert iou > 0.5


# ----------------------------------------------------------------- imitation


def test_imitation_parameters_and_value():
    assert _count(FeatureImitation(64, 2)) + _count(FeatureImitation(32, 3)) == 5_216
    torch.manual_seed(0)
    head = _head(anchors=[CAR], grid=(9, 9), x=(0.0, 16.0), y=(-8.0, 8.0))
    gt = torch.tensor([[[8.0, 0.0, -1.0, 6.0, 4.0, 1.5, 0.0]], [[0.0] * 7]])
    valid = torch.tensor([[True], [False]])
    mask = inbox_mask(head.bev_centres, gt, valid)
    assert mask.shape == (2, 9, 9) and mask[1].sum() == 0
    # centres 2 m apart: x in {6, 8, 10}, y in {-2 (edge: excluded), 0}: x 6..10 strictly
    # inside |dx| < 3, |dy| < 2 -> x = 6, 8, 10 and y = 0 only
    assert mask[0].sum() == 3 and mask[0, 4, 3:6].all()
    imi = FeatureImitation(8, 2)
    student, teacher = torch.randn(2, 8, 9, 9), torch.randn(2, 8, 9, 9)
    teacher[0, :, 4, 5] = 0  # an empty teacher cell is not imitated
    loss = imi(student, teacher, mask)
    pred = imi.adapter(student)
    sel = [(4, 3), (4, 4)]
    ref = sum(0.5 * (pred[0, :, y, x] - teacher[0, :, y, x]).pow(2).mean() for y, x in sel)
    torch.testing.assert_close(loss, ref / 10 / 2)  # normaliser max(2 / 2 frames, 10), B = 2
    loss.backward()
    assert imi.adapter.weight.grad is not None
    # too few cells: the running scale is not updated; many cells: it moves towards |t|
    torch.testing.assert_close(imi.scale, torch.ones(1, 8))
    full = torch.ones(2, 9, 9, dtype=torch.bool)
    imi(student, teacher, full)
    t = teacher.movedim(1, -1)[(teacher != 0).any(1)]
    torch.testing.assert_close(imi.scale, 0.99 + 0.01 * t.abs().mean(0, keepdim=True))


def test_imitation_volume_and_identity_adapter():
    imi = FeatureImitation(4, 3).eval()
    with torch.no_grad():
        imi.adapter.weight.copy_(torch.eye(4).view(4, 4, 1, 1, 1))
        imi.adapter.bias.zero_()
    x = torch.randn(1, 4, 3, 5, 6)
    mask = torch.rand(1, 5, 6) > 0.3
    assert imi(x, x.clone(), mask).abs() < 1e-12
    assert imi(x, x + 1, mask) > 0
