"""Element-wise detection losses of the anchor head (LIGA-Stereo / OpenPCDet ``loss_utils``).

These are the unreduced building blocks; the normalisers, weights and the reduction over
anchors and batch live in :meth:`mononerd.models.head.AnchorHead.loss`, which documents
them. The representation's losses (RGB, depth, SDF) are in :mod:`mononerd.models.losses`.

- :func:`sigmoid_focal_loss`: ``alpha_t (1 - p_t)^gamma BCE(x, t)`` per logit, with
  ``alpha_t = alpha`` for targets 1 and ``1 - alpha`` for 0, ``p_t`` the probability of
  the target (paper "Loss Function"; alpha 0.25, gamma 2).
- :func:`smooth_l1`: ``0.5 d^2 / beta`` for ``|d| < beta``, ``|d| - 0.5 beta`` otherwise
  (plain ``|d|`` for ``beta < 1e-5``).
- :func:`sin_difference`: replaces the angle code of prediction / target by
  ``sin(p) cos(t)`` / ``cos(p) sin(t)``, so that their difference is ``sin(p - t)``.
- :func:`direction_targets`: the direction bin of a heading,
  ``floor(limit_period(heading - offset, 0, 2 pi) / (2 pi / bins))``.

The normalisers' reduction over the processes is :func:`mononerd.models.layers.world_mean`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "direction_targets",
    "limit_period",
    "sigmoid_focal_loss",
    "sin_difference",
    "smooth_l1",
]


def limit_period(val: Tensor, offset: float = 0.5, period: float = math.pi) -> Tensor:
    """``val - floor(val / period + offset) * period``: ``val`` wrapped into
    ``[-offset * period, (1 - offset) * period)`` (OpenPCDet's ``limit_period``)."""
    return val - torch.floor(val / period + offset) * period


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25,
                       gamma: float = 2.0) -> Tensor:
    """Sigmoid focal loss per element (``targets`` in {0, 1}, same shape as ``logits``).

    Computed as ``alpha_t (t sigmoid(-x) + (1 - t) sigmoid(x))^gamma (t softplus(-x) +
    (1 - t) softplus(x))`` (``softplus(x) = log1p(exp(x))``): every factor keeps its
    relative precision for logits of either sign (tested against float64 on [-30, 30]).
    OpenPCDet's ``SigmoidFocalClassificationLoss`` (the authors' anchor head) takes the
    BCE as ``max(x, 0) - x t + log1p(exp(-|x|))`` but ``1 - p_t`` as ``1 - sigmoid(x)``
    for targets 1 (0 in float32 from x ~ 17); mmdetection's CPU ``py_sigmoid_focal_loss``
    (the 2D head's) the same ``1 - p_t`` and ``F.binary_cross_entropy_with_logits``, which
    rounds ``log(1 + exp(x))`` for targets 0 (relative error > 1e-5 below x ~ -5, 0 from
    x ~ -17). Equal to both in exact arithmetic; the values differ by float rounding.
    """
    alpha_t = targets * alpha + (1.0 - targets) * (1.0 - alpha)
    p_not_t = targets * torch.sigmoid(-logits) + (1.0 - targets) * torch.sigmoid(logits)
    bce = targets * F.softplus(-logits) + (1.0 - targets) * F.softplus(logits)
    return alpha_t * p_not_t.pow(gamma) * bce


def smooth_l1(diff: Tensor, beta: float) -> Tensor:
    """Smooth-L1 of a difference, element-wise."""
    n = diff.abs()
    if beta < 1e-5:
        return n
    return torch.where(n < beta, 0.5 * n * n / beta, n - 0.5 * beta)


def sin_difference(pred: Tensor, target: Tensor, dim: int = 6) -> tuple[Tensor, Tensor]:
    """``(pred', target')`` with column ``dim`` replaced by ``sin(p) cos(t)`` and
    ``cos(p) sin(t)`` (so ``pred' - target' = sin(p - t)`` there)."""
    p, t = pred[..., dim : dim + 1], target[..., dim : dim + 1]
    pe = torch.sin(p) * torch.cos(t)
    te = torch.cos(p) * torch.sin(t)
    pred = torch.cat([pred[..., :dim], pe, pred[..., dim + 1 :]], dim=-1)
    target = torch.cat([target[..., :dim], te, target[..., dim + 1 :]], dim=-1)
    return pred, target


def direction_targets(heading: Tensor, offset: float, num_bins: int) -> Tensor:
    """Direction bin (int64) of each heading: ``floor(limit_period(h - offset, 0, 2 pi) /
    (2 pi / num_bins))`` clamped to ``[0, num_bins - 1]``."""
    rot = limit_period(heading - offset, 0.0, 2.0 * math.pi)
    bins = torch.floor(rot / (2.0 * math.pi / num_bins)).long()
    return bins.clamp_(0, num_bins - 1)
