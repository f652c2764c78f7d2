"""Feature imitation of a LiDAR teacher (LIGA-Stereo Sec. 3.4; optional in MonoNeRD, off
by default: ``LossConfig.imitation = 0``).

The student's features (BEV map ``[B, C, Y, X]`` or volume ``[B, C, Z, Y, X]``) pass a
1x1 adapter conv (with bias, no ReLU) and are regressed onto the teacher's features of
the same shape, normalised channel-wise ("cw_scale"):

    loss = sum_{b, cells in mask} mean_c 0.5 (adapter(s) - t / scale)^2 / max(n, 10) / B

- mask ("inbox" mode): BEV cells whose centre (the anchor positions of the head, z
  ignored) lies strictly inside a GT box's footprint, for a volume repeated over Z, and
  where the teacher feature is not all zero;
- ``n``: number of masked cells per batch item (the mean over the batch, averaged over
  the processes when torch.distributed is initialised: the authors' normaliser, who ran
  one frame per GPU), ``B`` the local batch size;
- ``scale [C]``: a running mean of ``|t|`` over masked cells (momentum 0.99, initialised
  to 1), updated in training *after* it is used, and only from batches with more than 10
  masked cells (over all processes).

At the authors' KITTI setting (BEV, 64 channels) the adapter has 4,160 parameters, and
the volume one (32 channels, conv3d) 1,056: 5,216 together.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mononerd.models.layers import NORMALIZER_CLAMP, world_size, world_sum

__all__ = ["FeatureImitation", "inbox_mask"]

def inbox_mask(centres_xy: Tensor, gt_boxes_lidar: Tensor, gt_valid: Tensor) -> Tensor:
    """``[B, Y, X]`` bool: cell centre ``centres_xy [Y, X, 2]`` strictly inside the BEV
    footprint of one of the valid boxes ``gt_boxes_lidar [B, N, 7]`` (``gt_valid [B, N]``)."""
    c = centres_xy.reshape(1, -1, 1, 2).to(gt_boxes_lidar.dtype)
    b = gt_boxes_lidar[:, None, :, :]
    dx, dy = c[..., 0] - b[..., 0], c[..., 1] - b[..., 1]
    cos, sin = torch.cos(b[..., 6]), torch.sin(b[..., 6])
    u = dx * cos + dy * sin
    v = -dx * sin + dy * cos
    inside = (u.abs() < 0.5 * b[..., 3]) & (v.abs() < 0.5 * b[..., 4]) & gt_valid[:, None, :]
    return inside.any(-1).reshape(gt_boxes_lidar.shape[0], *centres_xy.shape[:2])


class FeatureImitation(nn.Module):
    """One imitation pair (see the module docstring).

    Args:
        channels: feature width of student and teacher (64 for BEV, 32 for the volume).
        dim: 2 (BEV map, ``Conv2d``) or 3 (volume, ``Conv3d``).
        momentum: of the running channel scale.

    ``forward(student, teacher, mask [B, Y, X]) -> loss`` (scalar, unweighted).
    """

    def __init__(self, channels: int = 64, dim: int = 2, momentum: float = 0.99):
        super().__init__()
        if dim not in (2, 3):
            raise ValueError(f"FeatureImitation: dim must be 2 or 3, got {dim}")
        conv = nn.Conv2d if dim == 2 else nn.Conv3d
        self.dim = dim
        self.momentum = momentum
        self.adapter = conv(channels, channels, kernel_size=1)
        self.register_buffer("scale", torch.ones(1, channels))

    def forward(self, student: Tensor, teacher: Tensor, mask: Tensor) -> Tensor:
        if student.shape != teacher.shape or student.dim() != self.dim + 2:
            raise ValueError(f"FeatureImitation: student {tuple(student.shape)} and teacher "
                             f"{tuple(teacher.shape)} must be equal [B, C, ...{self.dim}D]")
        B = student.shape[0]
        pred = self.adapter(student).movedim(1, -1)  # [B, ..., C]
        target = teacher.detach().movedim(1, -1)
        if self.dim == 3:
            mask = mask[:, None].expand(target.shape[:-1])
        pos = mask & (target != 0).any(-1)
        count = pos.sum().to(pred.dtype)
        normalizer = (world_sum(count.detach()) / (B * world_size())).clamp(min=NORMALIZER_CLAMP)
        t = target[pos]
        loss = (0.5 * (pred[pos] - t / self.scale) ** 2).mean(-1).sum() / normalizer / B
        if self.training:
            self._update(t)
        return loss

    @torch.no_grad()
    def _update(self, t: Tensor) -> None:
        n = world_sum(torch.tensor(float(t.shape[0]), device=t.device))
        if n <= 10:
            return
        s = world_sum(t.abs().sum(0, keepdim=True).to(self.scale.dtype))
        self.scale.mul_(self.momentum).add_(s / n, alpha=1.0 - self.momentum)
