"""Anchor-based BEV detection head (LIGA-Stereo ``DetHead`` on OpenPCDet's anchor head),
paper Sec. "Loss Function" (detection terms) and the LIGA-Stereo head it uses.

Pieces, in the order data flows through them:

- :func:`generate_anchors`: per class, ``len(rotations)`` anchors of size (l, w, h) at
  every BEV cell; centres on the corners-inclusive grid ``linspace(x0, x1, X)`` x
  ``linspace(y0, y1, Y)`` of the voxel range (OpenPCDet ``align_center: False``, feature
  map stride 1), ``z = bottom_height + h / 2``. Shape ``[Y, X, C, R, 7]``; the flat
  anchor index is ``((y X + x) C + c) R + r`` (525,312 anchors for KITTI's 304 x 288 x
  3 x 2), the order of the head's output channels.
- :func:`assign_targets`: OpenPCDet ``AxisAlignedTargetAssigner`` (no sampling).
- :class:`ResidualCoder`: OpenPCDet ``ResidualCoder`` (code size 7, ``div_by_diagonal``).
- :class:`AnchorHead`: the towers and output convs (``forward``), the losses (``loss``),
  the post-processing (``detect``).

Where this differs from the authors' code:

- anchor centres use ``linspace`` instead of a float32 ``arange`` (same grid; the last
  centre is exactly ``x1`` instead of within 1e-5 of it);
- the losses are exactly the authors' for one frame per process; for B frames in one
  process the normaliser is the batch mean of the positive counts, which equals the
  authors' 4 GPU x 1 frame training (their normaliser is averaged over the GPUs) rather
  than their per-process batch handling (see :meth:`AnchorHead.loss`);
- only ``xyz_for_angles = hwl_for_angles = True`` (the released configuration: every
  anchor regresses its own 7 codes) is implemented.

The detections become KITTI label lines outside the model
(:func:`mononerd.data.kitti_output.kitti_lines`).
"""

from __future__ import annotations

import math
from typing import Mapping, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mononerd.config import AnchorConfig, HeadConfig, ModelConfig
from mononerd.models.detection_losses import (
    direction_targets,
    limit_period,
    sigmoid_focal_loss,
    sin_difference,
    smooth_l1,
)
from mononerd.models.layers import NORMALIZER_CLAMP, conv_norm, world_mean

__all__ = [
    "AnchorHead",
    "ResidualCoder",
    "aligned_bev_boxes",
    "assign_targets",
    "boxes_in_range",
    "generate_anchors",
    "iou_aligned_bev",
]



# --------------------------------------------------------------------------- anchors


def generate_anchors(anchors: Sequence[AnchorConfig], x_range: Sequence[float],
                     y_range: Sequence[float], grid_shape: Sequence[int]) -> Tensor:
    """Anchors ``[Y, X, C, R, 7] = (x, y, z, l, w, h, rotation)`` (float32, pseudo-LiDAR).

    ``grid_shape = (Y, X)``: the BEV map size. Centres at ``linspace(x0, x1, X)`` and
    ``linspace(y0, y1, Y)`` (the range's corners included, not cell centres); every
    class needs the same number R of rotations.
    """
    Y, X = int(grid_shape[0]), int(grid_shape[1])
    R = {len(a.rotations) for a in anchors}
    if len(R) != 1:
        raise ValueError(f"generate_anchors: every class needs the same number of rotations, "
                         f"got {[len(a.rotations) for a in anchors]}")
    R = R.pop()
    xs = torch.linspace(float(x_range[0]), float(x_range[1]), X, dtype=torch.float64)
    ys = torch.linspace(float(y_range[0]), float(y_range[1]), Y, dtype=torch.float64)
    out = torch.zeros(Y, X, len(anchors), R, 7, dtype=torch.float64)
    out[..., 0] = xs.view(1, X, 1, 1)
    out[..., 1] = ys.view(Y, 1, 1, 1)
    for c, a in enumerate(anchors):
        l, w, h = a.size
        out[:, :, c, :, 2] = a.bottom_height + 0.5 * h
        out[:, :, c, :, 3:6] = torch.tensor([l, w, h], dtype=torch.float64)
        out[:, :, c, :, 6] = torch.tensor(a.rotations, dtype=torch.float64)
    return out.float()


def boxes_in_range(boxes: Tensor, limit: Sequence[float]) -> Tensor:
    """``[...]`` bool: at least one corner of each box ``[..., 7]`` inside the closed range
    ``limit = (x0, y0, z0, x1, y1, z1)`` (the authors' ``mask_boxes_outside_range_numpy``
    with ``min_num_corners = 1``)."""
    sx = boxes.new_tensor([1, 1, -1, -1, 1, 1, -1, -1]) * 0.5
    sy = boxes.new_tensor([1, -1, -1, 1, 1, -1, -1, 1]) * 0.5
    sz = boxes.new_tensor([-1, -1, -1, -1, 1, 1, 1, 1]) * 0.5
    b = boxes[..., None, :]
    u, v = sx * b[..., 3], sy * b[..., 4]
    cos, sin = torch.cos(b[..., 6]), torch.sin(b[..., 6])
    x = b[..., 0] + u * cos - v * sin
    y = b[..., 1] + u * sin + v * cos
    z = b[..., 2] + sz * b[..., 5]
    lo, hi = limit[:3], limit[3:]
    inside = ((x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
              & (z >= lo[2]) & (z <= hi[2]))
    return inside.any(-1)


# --------------------------------------------------------------------------- box coder


class ResidualCoder:
    """OpenPCDet ``ResidualCoder`` (code size 7, ``div_by_diagonal``), boxes and anchors
    ``[..., 7] = (x, y, z, l, w, h, heading)``::

        d = sqrt(la^2 + wa^2)
        code = ((x - xa) / d, (y - ya) / d, (z - za) / ha,
                log(l / la), log(w / wa), log(h / ha), limit_period(r - ra, 0.5, 2 pi))

    Sizes are clamped to >= 1e-5 before the logarithm. ``decode`` inverts it (the
    heading comes back as ``ra + code``, i.e. modulo 2 pi).
    """

    code_size = 7

    @staticmethod
    def encode(boxes: Tensor, anchors: Tensor) -> Tensor:
        xa, ya, za = anchors[..., 0], anchors[..., 1], anchors[..., 2]
        sa = anchors[..., 3:6].clamp(min=1e-5)
        sg = boxes[..., 3:6].clamp(min=1e-5)
        diag = torch.sqrt(sa[..., 0] ** 2 + sa[..., 1] ** 2)
        xt = (boxes[..., 0] - xa) / diag
        yt = (boxes[..., 1] - ya) / diag
        zt = (boxes[..., 2] - za) / sa[..., 2]
        st = torch.log(sg / sa)
        rt = limit_period(boxes[..., 6] - anchors[..., 6], 0.5, 2.0 * math.pi)
        return torch.cat([torch.stack([xt, yt, zt], -1), st, rt[..., None]], dim=-1)

    @staticmethod
    def decode(codes: Tensor, anchors: Tensor) -> Tensor:
        sa = anchors[..., 3:6]
        diag = torch.sqrt(sa[..., 0] ** 2 + sa[..., 1] ** 2)
        x = codes[..., 0] * diag + anchors[..., 0]
        y = codes[..., 1] * diag + anchors[..., 1]
        z = codes[..., 2] * sa[..., 2] + anchors[..., 2]
        s = torch.exp(codes[..., 3:6]) * sa
        r = codes[..., 6] + anchors[..., 6]
        return torch.cat([torch.stack([x, y, z], -1), s, r[..., None]], dim=-1)


# --------------------------------------------------------------------------- assignment


def aligned_bev_boxes(boxes: Tensor) -> Tensor:
    """``[..., 4] = (x1, y1, x2, y2)``: the axis-aligned BEV box nearest to each rotated
    box (length along x if ``|limit_period(heading, 0.5, pi)| < pi / 4``, else along y)."""
    rot = limit_period(boxes[..., 6], 0.5, math.pi).abs()
    along_x = (rot < math.pi / 4)[..., None]
    dims = torch.where(along_x, boxes[..., [3, 4]], boxes[..., [4, 3]])
    return torch.cat([boxes[..., 0:2] - dims / 2, boxes[..., 0:2] + dims / 2], dim=-1)


def iou_aligned_bev(a: Tensor, b: Tensor) -> Tensor:
    """IoU ``[..., N, M]`` of axis-aligned boxes ``a [..., N, 4]``, ``b [..., M, 4]``
    (union clamped to >= 1e-6, as OpenPCDet's ``boxes_iou_normal``)."""
    a, b = a[..., :, None, :], b[..., None, :, :]
    iw = (torch.minimum(a[..., 2], b[..., 2]) - torch.maximum(a[..., 0], b[..., 0])).clamp(min=0)
    ih = (torch.minimum(a[..., 3], b[..., 3]) - torch.maximum(a[..., 1], b[..., 1])).clamp(min=0)
    inter = iw * ih
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return inter / (area_a + area_b - inter).clamp(min=1e-6)


def assign_targets(anchors: Tensor, gt_boxes: Tensor, gt_classes: Tensor,
                   matched_thresholds: Sequence[float],
                   unmatched_thresholds: Sequence[float]) -> dict[str, Tensor]:
    """OpenPCDet's ``AxisAlignedTargetAssigner`` (``POS_FRACTION`` -1: no sampling), batched.

    Args:
        anchors: ``[L, C, R, 7]`` (L BEV locations, C classes, R rotations; the
            :func:`generate_anchors` grid reshaped). Flat anchor index ``(l C + c) R + r``.
        gt_boxes: ``[B, N, 7]`` pseudo-LiDAR boxes.
        gt_classes: ``[B, N]`` 1-based classes, 0 = padding (ignored).
        matched_thresholds / unmatched_thresholds: per class.

    For each class c, only the anchors of c and the GT boxes of class c + 1 take part;
    ``iou`` is the axis-aligned BEV IoU (:func:`aligned_bev_boxes`). An anchor is
    positive (label c + 1) if its best IoU is >= the matched threshold, or if it attains
    the best IoU of some GT (all tied anchors; not when that best IoU is 0); else
    background (0) if its best IoU is < the unmatched threshold; else ignored (-1). A
    positive regresses to its own best GT (the first on ties), also when it was forced by
    another GT. Without GT of the class all its anchors are background.

    Returns ``labels [B, A]`` int64, ``reg_targets [B, A, 7]`` (:class:`ResidualCoder`
    codes, 0 where not positive), ``gt_boxes [B, A, 7]`` (the matched GT, 0 where not
    positive), ``gt_index [B, A]`` (index into N, -1 where not positive); A = L C R.
    """
    L, C, R, _ = anchors.shape
    B, N = gt_classes.shape
    if len(matched_thresholds) != C or len(unmatched_thresholds) != C:
        raise ValueError(f"assign_targets: {C} anchor classes need {C} thresholds each")
    gt_boxes = gt_boxes.to(anchors.dtype)
    gt_bev = aligned_bev_boxes(gt_boxes)  # [B, N, 4]
    labels, index = [], []
    for c in range(C):
        a = anchors[:, c].reshape(L * R, 7)
        valid = gt_classes == c + 1  # [B, N]
        if N == 0:
            labels.append(torch.zeros(B, L * R, dtype=torch.long, device=anchors.device))
            index.append(torch.full((B, L * R), -1, dtype=torch.long, device=anchors.device))
            continue
        iou = iou_aligned_bev(aligned_bev_boxes(a)[None], gt_bev)  # [B, LR, N]
        iou = torch.where(valid[:, None, :], iou, iou.new_tensor(-1.0))
        a_max, a_arg = iou.max(-1).values, iou.argmax(-1)
        g_max = iou.max(1).values  # [B, N]
        g_max = torch.where(valid & (g_max > 0), g_max, g_max.new_tensor(float("nan")))
        forced = (iou == g_max[:, None, :]).any(-1)
        pos = forced | (a_max >= matched_thresholds[c])
        neg = (a_max < unmatched_thresholds[c]) & ~forced
        lab = torch.where(pos, c + 1, torch.where(neg, 0, -1))
        labels.append(lab)
        index.append(torch.where(pos, a_arg, -1))
    labels = torch.stack([t.view(B, L, R) for t in labels], 2).reshape(B, -1)
    gt_index = torch.stack([t.view(B, L, R) for t in index], 2).reshape(B, -1)
    pos = labels > 0
    flat = anchors.reshape(1, -1, 7).expand(B, -1, -1)
    if N > 0:
        matched = torch.gather(gt_boxes, 1, gt_index.clamp(min=0)[..., None].expand(-1, -1, 7))
        matched = torch.where(pos[..., None], matched, matched.new_zeros(()))
        targets = torch.where(pos[..., None], ResidualCoder.encode(matched, flat),
                              matched.new_zeros(()))
    else:
        matched = anchors.new_zeros(B, L * C * R, 7)
        targets = anchors.new_zeros(B, L * C * R, 7)
    return {"labels": labels, "reg_targets": targets, "gt_boxes": matched, "gt_index": gt_index}


# --------------------------------------------------------------------------- loss terms
# The pieces of :meth:`AnchorHead.loss`, in its order. Each returns a sum over the batch's
# anchors; the weight, the regression normaliser and the 1 / B are applied by the caller.


def _normalisers(pos: Tensor, sync: bool) -> tuple[Tensor, Tensor, Tensor]:
    """``(num_pos, P, reg_norm)`` of the positive mask ``pos [B, A]`` (bool).

    ``num_pos = mean_b |pos_b|`` (a float32 scalar); ``P = num_pos`` averaged over the
    processes when ``sync`` and torch.distributed is initialised
    (:func:`mononerd.models.layers.world_mean`), else ``num_pos``;
    ``reg_norm = max(P, NORMALIZER_CLAMP)`` (10), the normaliser of the regression terms.
    """
    num_pos = pos.sum(1).float().mean()
    P = world_mean(num_pos) if sync else num_pos
    return num_pos, P, P.clamp(min=NORMALIZER_CLAMP)


def _classification_sum(cls_logits: Tensor, labels: Tensor, P: Tensor, num_classes: int,
                        alpha: float, gamma: float) -> Tensor:
    """``sum_{b, a: labels >= 0} sum_k focal(cls_logits[b, a, k], y[b, a, k]) / (P + 10)``.

    ``cls_logits [B, A, C]``; ``labels [B, A]`` (0 background, c + 1 class c, -1
    ignored: weight 0); ``y`` the one-hot of the label without the background column
    (all zeros for background), ``focal`` :func:`sigmoid_focal_loss` with ``alpha``,
    ``gamma``; ``P`` the positive count (:func:`_normalisers`), its ``+ 10``
    ``NORMALIZER_CLAMP``. The division is per anchor (the authors' ``cls_weights``).
    """
    one_hot = F.one_hot(labels.clamp(min=0), num_classes + 1)[..., 1:]
    w = (labels >= 0).float() / (P + NORMALIZER_CLAMP)
    fl = sigmoid_focal_loss(cls_logits, one_hot.float(), alpha, gamma)
    return (fl * w[..., None]).sum()


def _box_regression_sum(deltas: Tensor, targets: Tensor, code_weights: Sequence[float],
                        beta: float) -> Tensor:
    """``sum_{i, j} smooth_l1(cw_j (d'_ij - t'_ij), beta)`` over the positive anchors.

    ``deltas [M, 7]`` the predicted codes, ``targets [M, 7]`` the assigned
    :class:`ResidualCoder` codes; ``d'``, ``t'`` the same with the angle code replaced by
    the sin-difference pair :func:`sin_difference` (``sin(a) cos(b)``, ``cos(a) sin(b)``);
    ``cw [7]`` the code weights.
    """
    ds, ts = sin_difference(deltas, targets)
    cw = ds.new_tensor(code_weights)
    return smooth_l1((ds - ts) * cw, beta).sum()


def _direction_sum(dir_logits: Tensor, headings: Tensor, dir_offset: float,
                   num_bins: int) -> Tensor:
    """``sum_i CE(dir_logits[i], bin(headings[i]))`` over the positive anchors.

    ``dir_logits [M, num_bins]``; ``headings [M]`` the GT headings (anchor heading +
    target angle code); ``bin`` :func:`direction_targets` (the bin of
    ``limit_period(heading - dir_offset, 0, 2 pi)`` among ``num_bins`` equal ones).
    """
    bins = direction_targets(headings, dir_offset, num_bins)
    return F.cross_entropy(dir_logits, bins, reduction="sum")


def _iou_sum(deltas: Tensor, anchors: Tensor, gt_boxes: Tensor) -> Tensor:
    """``sum_i (1 - iou_3d(decode(deltas[i], anchors[i]), gt_boxes[i]))`` over the
    positive anchors: ``deltas [M, 7]`` codes, ``anchors [M, 7]``, ``gt_boxes [M, 7]``
    the matched GT (pseudo-LiDAR); ``iou_3d`` the rotated 3D IoU
    (:func:`mononerd.ops.iou_3d`, aligned pairs), ``decode`` :meth:`ResidualCoder.decode`.
    """
    from mononerd.ops import iou_3d

    iou = iou_3d(ResidualCoder.decode(deltas, anchors), gt_boxes, aligned=True)
    return (1.0 - iou).sum()


# --------------------------------------------------------------------------- the head


class AnchorHead(nn.Module):
    """LIGA-Stereo ``DetHead``: towers, output convs, losses, post-processing.

    Args:
        head: the head's own section: towers (``num_convs`` x (3x3 conv no bias +
            GN(32)/BN + ReLU), separate for cls and box), anchors, direction classifier,
            post-processing.
        in_channels: BEV width (64).
        grid_shape: ``(Y, X)`` of the BEV map (304, 288 for KITTI).
        point_range: ``(x0, y0, z0, x1, y1, z1)``, the voxel grid's range: its x / y
            range places the anchors, and GT boxes without a corner inside it are
            dropped in training.
        weights: the weights of the terms ``cls``, ``loc``, ``dir``, ``iou`` (0 switches
            a term off); ``code_weights``, ``focal_alpha``, ``focal_gamma``,
            ``smooth_l1_beta``: as in :meth:`loss`.
        sync_normalizer: average the positive-anchor count over the processes when
            torch.distributed is initialised (the authors' ``dist_reduce_mean``); every
            process must then call :meth:`loss` together.

    :meth:`from_config` maps a :class:`~mononerd.config.ModelConfig` to these arguments.

    Output convs: ``conv_cls`` 3x3 -> ``NA * C`` (bias ``-log(99)``, weights N(0, 0.1)),
    ``conv_box`` 3x3 -> ``NA * 7`` (weights N(0, 0.02), PyTorch's default bias),
    ``conv_dir_cls`` 1x1 -> ``NA * num_dir_bins`` (PyTorch defaults), with
    ``NA = C * R`` anchors per location. 183,368 parameters for KITTI. Parameter names
    follow the authors' (``rpn3d_cls_convs``, ``rpn3d_bbox_convs``, ``conv_cls``,
    ``conv_box``, ``conv_dir_cls``).
    """

    def __init__(self, head: HeadConfig, in_channels: int, grid_shape: tuple[int, int],
                 point_range: Sequence[float], *,
                 weights: Optional[Mapping[str, float]] = None,
                 code_weights: Sequence[float] = (1.0,) * 7, focal_alpha: float = 0.25,
                 focal_gamma: float = 2.0, smooth_l1_beta: float = 1.0 / 9.0,
                 sync_normalizer: bool = True):
        super().__init__()
        self.cfg = head
        self.weights = {"cls": 1.0, "loc": 0.5, "dir": 0.2, "iou": 1.0, **(weights or {})}
        self.code_weights = tuple(code_weights)
        self.focal_alpha, self.focal_gamma = focal_alpha, focal_gamma
        self.smooth_l1_beta = smooth_l1_beta
        self.class_names = tuple(a.class_name for a in head.anchors)
        self.num_classes = C = len(head.anchors)
        self.grid_shape = (int(grid_shape[0]), int(grid_shape[1]))
        self.sync_normalizer = sync_normalizer
        self.range = tuple(point_range)
        x_range, y_range = (self.range[0], self.range[3]), (self.range[1], self.range[4])
        grid = generate_anchors(head.anchors, x_range, y_range, self.grid_shape)  # [Y,X,C,R,7]
        self.num_rotations = R = grid.shape[3]
        self.num_anchors_per_location = NA = C * R
        self.register_buffer("anchors", grid.reshape(-1, 7), persistent=False)
        self.register_buffer("bev_centres", grid[:, :, 0, 0, :2].clone(), persistent=False)

        if head.num_convs > 0:
            self.rpn3d_cls_convs = nn.Sequential(*[
                nn.Sequential(conv_norm(in_channels, in_channels, gn=head.gn),
                              nn.ReLU(inplace=True))
                for _ in range(head.num_convs)])
            self.rpn3d_bbox_convs = nn.Sequential(*[
                nn.Sequential(conv_norm(in_channels, in_channels, gn=head.gn),
                              nn.ReLU(inplace=True))
                for _ in range(head.num_convs)])
        else:
            self.rpn3d_cls_convs = self.rpn3d_bbox_convs = nn.Identity()
        self.conv_cls = nn.Conv2d(in_channels, NA * C, kernel_size=3, padding=1)
        self.conv_box = nn.Conv2d(in_channels, NA * ResidualCoder.code_size, 3, padding=1)
        self.conv_dir_cls = nn.Conv2d(in_channels, NA * head.num_dir_bins, kernel_size=1)
        nn.init.normal_(self.conv_cls.weight, std=0.1)
        nn.init.normal_(self.conv_box.weight, std=0.02)
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - 0.01) / 0.01))

    @classmethod
    def from_config(cls, model: ModelConfig, in_channels: int, grid_shape: tuple[int, int],
                    **kwargs) -> AnchorHead:
        """The head of a model config: ``model.head``, the detection weights of
        ``model.loss`` and the range of ``model.voxel``."""
        v, lc = model.voxel, model.loss
        return cls(model.head, in_channels, grid_shape,
                   (v.x[0], v.y[0], v.z[0], v.x[1], v.y[1], v.z[1]),
                   weights={"cls": lc.cls, "loc": lc.loc, "dir": lc.dir, "iou": lc.iou},
                   code_weights=lc.code_weights, focal_alpha=lc.focal_alpha,
                   focal_gamma=lc.focal_gamma, smooth_l1_beta=lc.smooth_l1_beta, **kwargs)

    # ------------------------------------------------------------------ forward
    def forward(self, features: Tensor) -> dict[str, Tensor]:
        """``features [B, in_channels, Y, X]`` -> raw predictions per anchor:
        ``cls_logits [B, A, C]``, ``box_deltas [B, A, 7]`` (residual codes),
        ``dir_logits [B, A, num_dir_bins]``."""
        if tuple(features.shape[-2:]) != self.grid_shape:
            raise ValueError(f"AnchorHead: BEV map {tuple(features.shape[-2:])} differs from the "
                             f"anchor grid {self.grid_shape}")
        B = features.shape[0]
        cls_f = self.rpn3d_cls_convs(features)
        box_f = self.rpn3d_bbox_convs(features)

        def flat(x: Tensor, k: int) -> Tensor:
            return x.permute(0, 2, 3, 1).reshape(B, -1, k)

        return {
            "cls_logits": flat(self.conv_cls(cls_f), self.num_classes),
            "box_deltas": flat(self.conv_box(box_f), ResidualCoder.code_size),
            "dir_logits": flat(self.conv_dir_cls(cls_f), self.cfg.num_dir_bins),
        }

    # ------------------------------------------------------------------ targets
    def assign(self, gt_boxes_lidar: Tensor, gt_classes: Tensor) -> dict[str, Tensor]:
        """:func:`assign_targets` on this head's anchors (GT as given: no range filter)."""
        Y, X = self.grid_shape
        return assign_targets(
            self.anchors.view(Y * X, self.num_classes, self.num_rotations, 7),
            gt_boxes_lidar, gt_classes,
            [a.matched_threshold for a in self.cfg.anchors],
            [a.unmatched_threshold for a in self.cfg.anchors])

    def drop_outside(self, gt_boxes_lidar: Tensor, gt_classes: Tensor) -> Tensor:
        """``gt_classes`` with 0 for boxes without a corner inside the voxel range."""
        keep = boxes_in_range(gt_boxes_lidar, self.range)
        return torch.where(keep, gt_classes, torch.zeros_like(gt_classes))

    # ------------------------------------------------------------------ losses
    def loss(self, preds: dict[str, Tensor], gt_boxes_lidar: Tensor,
             gt_classes: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Detection loss of a batch: ``(total, terms)``.

        ``gt_boxes_lidar [B, N, 7]``, ``gt_classes [B, N]`` (1-based, 0 = padding). Boxes
        without a corner inside the voxel x / y / z range are dropped first (the
        authors' ``mask_points_and_boxes_outside_range``), then targets are assigned.

        With ``P`` the mean over the batch of the number of positive anchors (averaged
        over the processes too, see ``sync_normalizer``; :func:`_normalisers`), ``B`` the
        batch size and the sums over the batch's anchors::

            cls = w_cls * sum_{labels >= 0} sum_k focal(cls_logit, one_hot) / (P + 10) / B
            loc = w_loc * sum_{pos} sum_j smooth_l1(cw_j (d'_j - t'_j)) / max(P, 10) / B
            dir = w_dir * sum_{pos} CE(dir_logits, bin(heading_gt)) / max(P, 10) / B
            iou = w_iou * sum_{pos} (1 - iou_3d(decode(d), gt)) / max(P, 10) / B

        (the sums: :func:`_classification_sum`, :func:`_box_regression_sum`,
        :func:`_direction_sum`, :func:`_iou_sum`). ``d'``, ``t'``: box codes with the
        sin-difference angle; ``bin``: :func:`direction_targets` with ``dir_offset`` (the
        GT heading is ``anchor + target code``, as the authors). This is the authors'
        loss for B = 1; for B > 1 it is what their 4-GPU x 1-frame training optimises
        with B GPUs (a shared normaliser), not the mean of B single-frame losses: with
        ``S_b`` the un-normalised sum of frame b, ``cls = w (S_1 + ... + S_B) / (P + 10) / B``.

        ``terms``: ``cls``, ``loc``, ``dir``, ``iou`` already weighted (``total`` is their
        sum; a term with weight 0 is not computed and reported as 0), detached, plus
        ``num_pos`` (P, before the process average).
        """
        lw = self.weights
        cls_logits = preds["cls_logits"].float()
        deltas = preds["box_deltas"].float()
        dir_logits = preds["dir_logits"].float()
        B = cls_logits.shape[0]
        gt_boxes_lidar = gt_boxes_lidar.to(cls_logits.device, torch.float32)
        gt_classes = self.drop_outside(gt_boxes_lidar, gt_classes.to(cls_logits.device))
        with torch.no_grad():
            t = self.assign(gt_boxes_lidar, gt_classes)
        labels = t["labels"]
        pos = labels > 0
        num_pos, P, reg_norm = _normalisers(pos, self.sync_normalizer)
        zero = cls_logits.sum() * 0.0
        terms = {"cls": zero, "loc": zero, "dir": zero}

        if lw["cls"]:
            fl = _classification_sum(cls_logits, labels, P, self.num_classes,
                                     self.focal_alpha, self.focal_gamma)
            terms["cls"] = lw["cls"] * fl / B
        anchors = self.anchors.unsqueeze(0).expand(B, -1, -1)[pos]
        d, tg = deltas[pos], t["reg_targets"][pos]
        if lw["loc"]:
            sl1 = _box_regression_sum(d, tg, self.code_weights, self.smooth_l1_beta)
            terms["loc"] = lw["loc"] * sl1 / reg_norm / B
        if lw["dir"]:
            ce = _direction_sum(dir_logits[pos], tg[:, 6] + anchors[:, 6], self.cfg.dir_offset,
                                self.cfg.num_dir_bins)
            terms["dir"] = lw["dir"] * ce / reg_norm / B
        if lw["iou"] and d.shape[0] > 0:
            terms["iou"] = lw["iou"] * _iou_sum(d, anchors, t["gt_boxes"][pos]) / reg_norm / B
        else:
            terms["iou"] = zero + deltas.sum() * 0.0
        total = terms["cls"] + terms["loc"] + terms["dir"] + terms["iou"]
        out = {k: v.detach() for k, v in terms.items()}
        out["num_pos"] = num_pos.detach()
        return total, out

    # ------------------------------------------------------------------ inference
    def decode(self, preds: dict[str, Tensor]) -> Tensor:
        """Decoded boxes ``[B, A, 7]`` with the direction classifier applied (OpenPCDet):
        ``h = limit_period(h - dir_offset, dir_limit_offset, T) + dir_offset + T * bin``,
        ``T = 2 pi / num_dir_bins``, ``bin`` the argmax of ``dir_logits``."""
        deltas = preds["box_deltas"].float()
        boxes = ResidualCoder.decode(deltas, self.anchors.unsqueeze(0))
        period = 2.0 * math.pi / self.cfg.num_dir_bins
        bins = preds["dir_logits"].argmax(-1).to(boxes.dtype)
        rot = limit_period(boxes[..., 6] - self.cfg.dir_offset, self.cfg.dir_limit_offset, period)
        heading = rot + self.cfg.dir_offset + period * bins
        return torch.cat([boxes[..., :6], heading[..., None]], dim=-1)

    @torch.no_grad()
    def detect(self, preds: dict[str, Tensor]) -> list[dict[str, Tensor]]:
        """Per frame: ``boxes_lidar [N, 7]``, ``scores [N]``, ``labels [N]`` (0-based class).

        OpenPCDet's multi-class NMS: for each class k, every anchor whose sigmoid score
        of k is >= ``score_threshold`` (anchors of any class), the ``nms_pre`` best,
        rotated BEV NMS (:func:`mononerd.ops.nms_bev`) at ``nms_threshold``, at most
        ``nms_post`` kept; the classes are concatenated in order (scores descending
        within a class).
        """
        from mononerd.ops import nms_bev

        hc = self.cfg
        scores = torch.sigmoid(preds["cls_logits"].float())
        boxes = self.decode(preds)
        out = []
        for b in range(scores.shape[0]):
            keep_boxes, keep_scores, keep_labels = [], [], []
            for k in range(self.num_classes):
                s = scores[b, :, k]
                idx = torch.nonzero(s >= hc.score_threshold).view(-1)
                if idx.numel() > 0:
                    top_s, top = torch.topk(s[idx], min(hc.nms_pre, idx.numel()))
                    idx = idx[top]
                    kept = nms_bev(boxes[b, idx].contiguous(), top_s.contiguous(),
                                   hc.nms_threshold)[: hc.nms_post]
                    idx = idx[kept]
                keep_boxes.append(boxes[b, idx])
                keep_scores.append(s[idx])
                keep_labels.append(torch.full_like(idx, k))
            out.append({"boxes_lidar": torch.cat(keep_boxes), "scores": torch.cat(keep_scores),
                        "labels": torch.cat(keep_labels)})
        return out
