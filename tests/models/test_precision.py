"""Float-precision cases found by running mmdetection's / OpenPCDet's code beside ours:
the ATSS candidate distances and the sigmoid focal loss at large |logits|."""

from __future__ import annotations

import math

import torch

from mononerd.models.aux2d import atss_assign, level_anchors
from mononerd.models.detection_losses import sigmoid_focal_loss


def _kitti_anchors():
    strides = [4, 8, 16, 32, 64]
    sizes = [(math.ceil(320 / s), math.ceil(1280 / s)) for s in strides]
    levels = level_anchors(sizes, strides, 16.0)
    return torch.cat(levels), [a.shape[0] for a in levels]


def test_atss_candidates_are_the_exactly_nearest():
    """The issue's box on the anchors of a 320 x 1280 image, centred on a point between
    the anchor rows y = 0 and y = 4: the 9th candidate of stride 4 is the anchor at
    (1160, 0), not (1160, 4) (float32 cdist in matrix-multiply mode swapped them)."""
    anchors, counts = _kitti_anchors()
    box = torch.tensor([[1125.17, -52.26, 1187.98, 71.14]])
    point = torch.tensor([[1153.5, 1.99]])
    centres = (anchors[:, :2] + anchors[:, 2:]) / 2
    got = atss_assign(anchors, counts, box, point, topk=9)
    want = atss_assign(anchors.double(), counts, box.double(), point.double(), topk=9)
    assert torch.equal(got, want)
    # the candidates of stride 4 by exact (float64) distance: (1160, 0) is the 9th
    d = (centres[: counts[0]].double() - point.double()).norm(dim=1)
    nine = centres[d.topk(9, largest=False).indices].tolist()
    assert [1160.0, 0.0] in nine and [1160.0, 4.0] not in nine
    pos = centres[got >= 0].tolist()
    assert [1160.0, 0.0] in pos and [1160.0, 4.0] not in pos


def _focal64(x, t, alpha=0.25, gamma=2.0):
    x, t = x.double(), t.double()
    p = torch.sigmoid(x)
    p_not_t = torch.where(t > 0, torch.sigmoid(-x), p)
    bce = torch.where(t > 0, torch.nn.functional.softplus(-x), torch.nn.functional.softplus(x))
    return torch.where(t > 0, alpha, 1 - alpha) * p_not_t**gamma * bce


def test_focal_loss_relative_precision_over_all_logits():
    """Relative error against float64 for both targets on logits in [-30, 30] (with the
    cancelling side, target 0 at logits < -5 and target 1 at > 5, the hard cases)."""
    x = torch.linspace(-30.0, 30.0, 241)
    for target in (0.0, 1.0):
        t = torch.full_like(x, target)
        for gamma in (2.0, 0.0):
            got = sigmoid_focal_loss(x, t, 0.25, gamma).double()
            want = _focal64(x, t, 0.25, gamma)
            rel = ((got - want).abs() / want).max().item()
            assert rel < 2e-5, (target, gamma, rel)


def test_focal_loss_gradient_is_finite_and_matches_float64():
    x = torch.linspace(-30.0, 30.0, 61, requires_grad=True)
    t = (torch.arange(61) % 2).float()
    sigmoid_focal_loss(x, t).sum().backward()
    x64 = x.detach().double().requires_grad_()
    _focal64(x64, t).sum().backward()
    assert torch.isfinite(x.grad).all()
    torch.testing.assert_close(x.grad.double(), x64.grad, rtol=1e-4, atol=1e-30)
