"""The optional 2D auxiliary head (LIGA-Stereo's ``MMDet2DHead`` with an ``ATSSAdvHead``):
2D box detection on the image features as an extra training signal for the backbone.

On when ``model.loss.aux_2d > 0``. It is off in every shipped config; the authors'
released KITTI config (``mononerd.3d-and-bev``) trains with it at weight 1
(``loss.aux_2d: 1.0``). Its loss is added to the detector's total with that weight; in
eval its 2D detections are returned next to the 3D ones. The layers, with the authors' KITTI sizes:

- :class:`SemanticBranch` (the authors' neck ``rpnconv``): on the neck's 512-channel
  context map at H/4 x W/4, 3x3 conv 512 -> 128 (no bias) + GN(32) + ReLU, 3x3 conv
  128 -> 32 + GN(32) + ReLU: 627,008 parameters.
- :class:`FPN` (mmdetection ``FPN``, one input, ``add_extra_convs="on_output"``): 1x1
  lateral conv 32 -> 64, 3x3 output conv, then ``num_levels - 1`` stride-2 3x3 convs each
  on the previous output (no ReLU between them): levels at strides 4, 8, 16, 32, 64 of
  the input; 186,752 parameters. Branch and FPN take the representation's initialisation
  (conv weights N(0, 2 / (k^2 out)); the FPN's biases keep PyTorch's default).
- :class:`ATSSHead` (``ATSSAdvHead``, ``reg_class_agnostic: False``): shared over the
  levels, ``stacked_convs`` x (3x3 conv, no bias, GN(32), ReLU) for classification and
  for regression; 3x3 output convs to C class logits, 4 C box deltas (one box per class)
  and 1 centerness logit; a learnable scale per level on the deltas; weights N(0, 0.01),
  class bias -log(99): 305,173 parameters for C = 3.

Targets and losses (:meth:`Aux2DHead.loss`):

- GT boxes (``targets``): ``"projected"`` (the authors', ``stereo_dataset_template.py``):
  :func:`projected_boxes_2d` of the 3D boxes ``gt_boxes_cam`` through the input's
  ``P2``, clipped to the input image; ``"label"``: the label's 2D boxes ``gt_boxes_2d``;
- anchors: one square anchor of side ``anchor_scale x s`` centred at ``(s j, s i)`` of
  every feature pixel (i, j) of the level of stride ``s`` (mmdetection's generator
  with ``center_offset = 0``);
- :func:`atss_assign`, with the GT point the projection of the 3D box centre
  (``ATSS3DCenterAssigner``, ``use_3d_center``) or the 2D box centre;
- :class:`DeltaXYWHCoder` box codes (``target_stds``);
- sigmoid focal classification loss over all anchors, GIoU loss of the decoded positive
  boxes weighted by their centerness target, BCE of the centerness logit against
  ``centerness_target``; normalised as the authors (see :meth:`Aux2DHead.loss`).

Where this differs from the authors' code: the GIoU target and the centerness target
use the GT box itself rather than ``decode(encode(gt))`` (equal but for rounding and
mmdetection's width-ratio clamp at 1000 / 16, which needs a box 62x its anchor);
2D boxes of one frame need no ignore regions (the authors pass none either).
"""

from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mononerd.config import Aux2DConfig
from mononerd.models.detection_losses import sigmoid_focal_loss
from mononerd.models.head import iou_aligned_bev
from mononerd.models.layers import conv_norm, init_weights, world_mean

__all__ = ["SemanticBranch", "FPN", "ATSSHead", "Aux2DHead", "DeltaXYWHCoder",
           "level_anchors", "atss_assign", "centerness_target", "giou_aligned",
           "project_centres", "projected_boxes_2d"]

# mmdetection's bound on |log(w / w_anchor)| when decoding
_MAX_RATIO = abs(math.log(16.0 / 1000.0))


def _conv_gn(cin: int, cout: int) -> list[nn.Module]:
    """3x3 conv (no bias) + GroupNorm (32 groups, fewer for narrow test widths) + ReLU."""
    return [*conv_norm(cin, cout, gn=True, groups=min(32, cout)), nn.ReLU()]


class SemanticBranch(nn.Sequential):
    """The authors' ``rpnconv``: context [B, in, h, w] -> [B, widths[1], h, w]."""

    def __init__(self, in_channels: int, widths: Sequence[int] = (128, 32)):
        super().__init__(*_conv_gn(in_channels, widths[0]), *_conv_gn(widths[0], widths[1]))


class FPN(nn.Module):
    """One-input FPN with extra levels on its output: [B, in, h, w] -> ``num_levels``
    maps [B, out, ceil(h / 2^l), ceil(w / 2^l)], l = 0 .. num_levels - 1."""

    def __init__(self, in_channels: int, out_channels: int = 64, num_levels: int = 5):
        super().__init__()
        if num_levels < 1:
            raise ValueError(f"FPN: num_levels must be >= 1, got {num_levels}")
        self.lateral = nn.Conv2d(in_channels, out_channels, 1)
        self.output = nn.Conv2d(out_channels, out_channels, 3, 1, 1)
        self.extra = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, 2, 1)
                                   for _ in range(num_levels - 1))

    def forward(self, x: Tensor) -> list[Tensor]:
        levels = [self.output(self.lateral(x))]
        for conv in self.extra:
            levels.append(conv(levels[-1]))
        return levels


class ATSSHead(nn.Module):
    """Per level [B, in, h, w] -> ``cls`` [B, C, h, w], ``box`` [B, 4 C, h, w] (delta k of
    class c in channel k C + c, the authors' layout), ``centerness`` [B, 1, h, w]."""

    def __init__(self, num_classes: int, in_channels: int = 64, feat_channels: int = 64,
                 stacked_convs: int = 4, num_levels: int = 5):
        super().__init__()
        self.num_classes = num_classes

        def tower() -> nn.Sequential:
            return nn.Sequential(*[m for i in range(stacked_convs) for m in
                                   _conv_gn(in_channels if i == 0 else feat_channels,
                                            feat_channels)])

        self.cls_convs, self.reg_convs = tower(), tower()
        self.atss_cls = nn.Conv2d(feat_channels, num_classes, 3, padding=1)
        self.atss_reg = nn.Conv2d(feat_channels, 4 * num_classes, 3, padding=1)
        self.atss_centerness = nn.Conv2d(feat_channels, 1, 3, padding=1)
        self.scales = nn.Parameter(torch.ones(num_levels))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.normal_(m.weight, 0.0, 0.01)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.constant_(self.atss_cls.bias, -math.log((1 - 0.01) / 0.01))

    def forward(self, levels: Sequence[Tensor]) -> dict[str, list[Tensor]]:
        out: dict[str, list[Tensor]] = {"cls": [], "box": [], "centerness": []}
        for level, x in enumerate(levels):
            c, r = self.cls_convs(x), self.reg_convs(x)
            out["cls"].append(self.atss_cls(c))
            out["box"].append(self.atss_reg(r) * self.scales[level])
            out["centerness"].append(self.atss_centerness(r))
        return out


# --------------------------------------------------------------------------- geometry


def level_anchors(sizes: Sequence[tuple[int, int]], strides: Sequence[int], scale: float,
                  device=None, dtype=torch.float32) -> list[Tensor]:
    """Per level ``[h w, 4]`` (x1, y1, x2, y2), row-major over the feature pixels: the
    square of side ``scale x s`` centred at ``(s j, s i)``."""
    out = []
    for (h, w), s in zip(sizes, strides):
        ys = torch.arange(h, device=device, dtype=dtype) * s
        xs = torch.arange(w, device=device, dtype=dtype) * s
        cy, cx = torch.meshgrid(ys, xs, indexing="ij")
        half = 0.5 * scale * s
        c = torch.stack([cx.reshape(-1), cy.reshape(-1)], dim=1)
        out.append(torch.cat([c - half, c + half], dim=1))
    return out


class DeltaXYWHCoder:
    """mmdetection's ``DeltaXYWHBBoxCoder`` (means 0): for an anchor of centre (px, py)
    and size (pw, ph), ``d = ((gx - px) / pw, (gy - py) / ph, log(gw / pw), log(gh / ph))
    / stds``; decoding clamps the log-size terms to ``|log(16 / 1000)|`` and can clip
    the box to an image of ``max_shape = (H, W)``."""

    def __init__(self, stds: Sequence[float] = (0.1, 0.1, 0.2, 0.2)):
        self.stds = tuple(float(s) for s in stds)

    @staticmethod
    def _cwh(b: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        return ((b[..., 0] + b[..., 2]) * 0.5, (b[..., 1] + b[..., 3]) * 0.5,
                b[..., 2] - b[..., 0], b[..., 3] - b[..., 1])

    def encode(self, anchors: Tensor, boxes: Tensor) -> Tensor:
        px, py, pw, ph = self._cwh(anchors)
        gx, gy, gw, gh = self._cwh(boxes)
        d = torch.stack([(gx - px) / pw, (gy - py) / ph, torch.log(gw / pw),
                         torch.log(gh / ph)], dim=-1)
        return d / d.new_tensor(self.stds)

    def decode(self, anchors: Tensor, deltas: Tensor,
               max_shape: Optional[tuple[int, int]] = None) -> Tensor:
        d = deltas * deltas.new_tensor(self.stds)
        px, py, pw, ph = self._cwh(anchors)
        dw, dh = d[..., 2].clamp(-_MAX_RATIO, _MAX_RATIO), d[..., 3].clamp(-_MAX_RATIO, _MAX_RATIO)
        gx, gy = px + pw * d[..., 0], py + ph * d[..., 1]
        gw, gh = pw * dw.exp(), ph * dh.exp()
        x1, y1, x2, y2 = gx - 0.5 * gw, gy - 0.5 * gh, gx + 0.5 * gw, gy + 0.5 * gh
        if max_shape is not None:
            H, W = max_shape
            x1, x2 = x1.clamp(0, W), x2.clamp(0, W)
            y1, y2 = y1.clamp(0, H), y2.clamp(0, H)
        return torch.stack([x1, y1, x2, y2], dim=-1)


def giou_aligned(a: Tensor, b: Tensor, eps: float = 1e-6) -> Tensor:
    """Generalised IoU of ``a[i]`` and ``b[i]`` ([N, 4] each): ``IoU - (E - U) / E`` with
    ``U`` the union and ``E`` the area of the smallest enclosing box (both >= eps)."""
    lt, rb = torch.maximum(a[:, :2], b[:, :2]), torch.minimum(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(dim=1)
    area_a = (a[:, 2:] - a[:, :2]).prod(dim=1)
    area_b = (b[:, 2:] - b[:, :2]).prod(dim=1)
    union = (area_a + area_b - inter).clamp(min=eps)
    enclose = (torch.maximum(a[:, 2:], b[:, 2:]) - torch.minimum(a[:, :2], b[:, :2]))
    enclose = enclose.clamp(min=0).prod(dim=1).clamp(min=eps)
    return inter / union - (enclose - union) / enclose


def centerness_target(anchors: Tensor, boxes: Tensor) -> Tensor:
    """FCOS / ATSS centerness of each anchor centre in its box ([N, 4] each), with l, t,
    r, b its distances to the box sides: ``sqrt(min(l, r) / max(l, r) * min(t, b) /
    max(t, b))``."""
    cx, cy = (anchors[:, 0] + anchors[:, 2]) * 0.5, (anchors[:, 1] + anchors[:, 3]) * 0.5
    lr = torch.stack([cx - boxes[:, 0], boxes[:, 2] - cx], dim=1)
    tb = torch.stack([cy - boxes[:, 1], boxes[:, 3] - cy], dim=1)
    return torch.sqrt((lr.min(1).values / lr.max(1).values)
                      * (tb.min(1).values / tb.max(1).values))


def project_centres(boxes_cam: Tensor, P2: Tensor, fallback: Tensor) -> Tensor:
    """Image points [N, 2] of the centres of camera boxes [N, 7] (x, y, z, h, w, l, ry;
    bottom centre) through ``P2`` [3, 4]; a centre less than 0.1 m in front of the
    camera gets the ``fallback`` point [N, 2] (the 2D box centre)."""
    c = boxes_cam[:, :3].clone()
    c[:, 1] -= 0.5 * boxes_cam[:, 3]
    uvw = torch.cat([c, torch.ones_like(c[:, :1])], dim=1) @ P2.t()
    ok = uvw[:, 2] > 0.1
    uv = uvw[:, :2] / torch.where(ok, uvw[:, 2], torch.ones_like(uvw[:, 2]))[:, None]
    return torch.where(ok[:, None], uv, fallback)


@torch.no_grad()
def projected_boxes_2d(boxes_cam: Tensor, P2: Tensor, image_hw, size: int = 7
                       ) -> tuple[Tensor, Tensor]:
    """The authors' 2D targets (``boxes3d_kitti_camera_to_imageboxes`` with
    ``fix_neg_z_bug``): ``(boxes [N, 4] (x1, y1, x2, y2), valid [N])`` of camera boxes
    ``[N, 7]`` (x, y, z, h, w, l, ry; bottom centre) through ``P2 [3, 4]``.

    The ``size^3`` points of a regular grid over each box (corners included: the local
    offsets ``linspace(-1/2, 1/2, size)`` times (l, h, w), the height upwards from the
    bottom) are projected as the authors' ``rect_to_img``: ``u = P2[0] [X; 1] / z``,
    ``v = P2[1] [X; 1] / z`` with ``z`` the point's camera-rect depth (not the homogeneous
    coordinate ``P2[2] [X; 1]``, which differs by ``P2[2, 3]``, 2.7 mm on KITTI); the box
    spans the points with ``z > 0``, clipped to ``[0, W - 1] x [0, H - 1]`` of
    ``image_hw = (H, W)``. For a box wholly in front of the camera this is the box of its
    8 projected corners. ``valid`` is False for a box without a point in front of the
    camera (its row is 0; the authors' code fails on it)."""
    N = boxes_cam.shape[0]
    b = boxes_cam.to(P2.dtype)
    lin = torch.linspace(-0.5, 0.5, size, dtype=b.dtype, device=b.device)
    gx, gy, gz = torch.meshgrid(lin, lin, lin, indexing="ij")
    h, w, l = b[:, 3:4], b[:, 4:5], b[:, 5:6]
    a = gx.reshape(1, -1) * l                                          # along the length
    c = gz.reshape(1, -1) * w                                          # along the width
    y = b[:, 1:2] + gy.reshape(1, -1) * h - 0.5 * h                    # bottom .. top
    cos, sin = torch.cos(b[:, 6:7]), torch.sin(b[:, 6:7])
    x = b[:, 0:1] + a * cos + c * sin
    z = b[:, 2:3] - a * sin + c * cos
    pts = torch.stack([x, y, z, torch.ones_like(x)], dim=-1)           # [N, S, 4]
    uv = (pts @ P2[:2].t()) / torch.where(z > 0, z, torch.ones_like(z))[..., None]
    front = z > 0
    big = torch.finfo(uv.dtype).max
    lo = torch.where(front[..., None], uv, torch.full_like(uv, big)).amin(dim=1)
    hi = torch.where(front[..., None], uv, torch.full_like(uv, -big)).amax(dim=1)
    valid = front.any(dim=1)
    H, W = (float(v) for v in image_hw)
    box = torch.cat([lo, hi], dim=1)
    box = torch.stack([box[:, 0].clamp(0, W - 1), box[:, 1].clamp(0, H - 1),
                       box[:, 2].clamp(0, W - 1), box[:, 3].clamp(0, H - 1)], dim=1)
    return torch.where(valid[:, None], box, torch.zeros_like(box)).reshape(N, 4), valid


@torch.no_grad()
def atss_assign(anchors: Tensor, level_counts: Sequence[int], gt_boxes: Tensor,
                gt_points: Tensor, topk: int = 9) -> Tensor:
    """Adaptive training sample selection (Zhang et al., CVPR 2020) for one image.

    ``anchors [A, 4]`` (levels concatenated, ``level_counts`` anchors each),
    ``gt_boxes [N, 4]``, ``gt_points [N, 2]`` (the point each GT is centred on). For each
    GT: on every level the ``topk`` anchors whose centres are nearest its point are
    candidates; a candidate is positive if its IoU with the GT is >= the mean + the
    (unbiased) standard deviation of the candidates' IoUs and its centre lies inside
    the GT box by more than 0.01 px. An anchor positive for several GTs takes the one
    of highest IoU. Returns the GT index of every anchor [A] (-1: background).

    The distances are ``sqrt((c - p)^2 summed over x, y)`` from the coordinate differences,
    as mmdetection's ``ATSSAssigner``; before, ``torch.cdist`` (matrix-multiply mode,
    ``|c|^2 + |p|^2 - 2 c.p``) erred by up to ~0.03 px in float32 at image widths of
    1280 and could pick a farther anchor as the ``topk``-th candidate (a float-rounding
    change of the assignment, only where two candidates are that close to a tie).
    """
    A, N = anchors.shape[0], gt_boxes.shape[0]
    assigned = torch.full((A,), -1, dtype=torch.long, device=anchors.device)
    if N == 0 or A == 0:
        return assigned
    iou = iou_aligned_bev(anchors, gt_boxes)                                  # [A, N]
    centres = (anchors[:, :2] + anchors[:, 2:]) * 0.5
    # exact differences (as mmdetection's ATSSAssigner): torch.cdist's matrix-multiply
    # mode errs by ~0.03 px at x ~ 1000 in float32 and can swap the topk-th candidate
    dist = (centres[:, None, :] - gt_points.to(centres.dtype)[None]).pow(2).sum(-1).sqrt()
    candidates, start = [], 0
    for n in level_counts:
        k = min(topk, n)
        if k > 0:
            candidates.append(dist[start:start + n].topk(k, dim=0, largest=False).indices
                              + start)
        start += n
    cand = torch.cat(candidates, dim=0)                                       # [K, N]
    cand_iou = iou.gather(0, cand)
    threshold = cand_iou.mean(0) + (cand_iou.std(0) if cand.shape[0] > 1 else 0.0)
    c = centres[cand]                                                         # [K, N, 2]
    inside = torch.stack([c[..., 0] - gt_boxes[:, 0], c[..., 1] - gt_boxes[:, 1],
                          gt_boxes[:, 2] - c[..., 0], gt_boxes[:, 3] - c[..., 1]],
                         dim=-1).min(-1).values > 0.01
    pos = (cand_iou >= threshold) & inside
    masked = torch.full_like(iou, -math.inf)
    gt_idx = torch.arange(N, device=anchors.device).expand_as(cand)
    masked[cand[pos], gt_idx[pos]] = iou[cand[pos], gt_idx[pos]]
    best, arg = masked.max(dim=1)
    return torch.where(best > -math.inf, arg, assigned)


# --------------------------------------------------------------------------- the head


class Aux2DHead(nn.Module):
    """Branch + FPN + ATSS head on the neck's context map; losses and 2D detections.

    Args:
        cfg: :class:`mononerd.config.Aux2DConfig`.
        num_classes: C (the config's classes; GT labels are 1-based class indices).
        context_channels: width of the neck's context map (512 for KITTI).
        stride: its stride in input pixels (4).
        focal_alpha, focal_gamma: of the classification loss.
        sync_normalizer: average the normalisers over the processes when
            torch.distributed is initialised (the authors' ``reduce_mean``).
    """

    def __init__(self, cfg: Aux2DConfig, num_classes: int, context_channels: int,
                 stride: int = 4, focal_alpha: float = 0.25, focal_gamma: float = 2.0,
                 sync_normalizer: bool = True):
        super().__init__()
        self.cfg = cfg
        self.num_classes = num_classes
        self.strides = tuple(stride * 2 ** level for level in range(cfg.num_levels))
        self.focal = (focal_alpha, focal_gamma)
        self.sync_normalizer = sync_normalizer
        self.coder = DeltaXYWHCoder(cfg.target_stds)
        self.branch = SemanticBranch(context_channels, cfg.branch)
        self.fpn = FPN(cfg.branch[1], cfg.fpn_channels, cfg.num_levels)
        self.head = ATSSHead(num_classes, cfg.fpn_channels, cfg.feat_channels,
                             cfg.stacked_convs, cfg.num_levels)
        init_weights(self.branch, 1)
        init_weights(self.fpn, 1)

    def forward(self, context: Tensor) -> dict[str, Any]:
        """``context`` [B, 512, h, w] -> per level lists ``cls``, ``box``, ``centerness``
        (see :class:`ATSSHead`) and ``anchors`` (per level [h_l w_l, 4])."""
        out = self.head(self.fpn(self.branch(context)))
        sizes = [tuple(x.shape[-2:]) for x in out["cls"]]
        out["anchors"] = level_anchors(sizes, self.strides, self.cfg.anchor_scale,
                                       context.device)
        return out

    @staticmethod
    def _flat(maps: list[Tensor], k: int) -> Tensor:
        """Per-level [B, k, h, w] maps -> [B, sum(h w), k]."""
        return torch.cat([m.permute(0, 2, 3, 1).reshape(m.shape[0], -1, k) for m in maps], 1)

    def _targets(self, anchors: Tensor, counts: list[int], boxes: Tensor, points: Tensor,
                 labels: Tensor) -> tuple[Tensor, Tensor]:
        """``(labels [A] in 0..C, C = background; GT box per anchor [A, 4])``."""
        gt = atss_assign(anchors, counts, boxes, points, self.cfg.topk)
        pos = gt >= 0
        target_labels = torch.full_like(gt, self.num_classes)
        target_labels[pos] = labels[gt[pos]]
        target_boxes = anchors.new_zeros(anchors.shape)
        target_boxes[pos] = boxes[gt[pos]].to(anchors.dtype)
        return target_labels, target_boxes

    def loss(self, out: dict[str, Any], batch: dict[str, Any]) -> tuple[Tensor, dict[str, Tensor]]:
        """The 2D loss of a batch: ``(total, terms)``.

        GT: ``gt_classes [B, N]`` (1-based, 0 = padding), ``gt_boxes_cam [B, N, 7]`` and
        ``camera`` (its P2 and input shape; ``targets: projected``; boxes without a point
        in front of the camera are left out) or ``gt_boxes_2d [B, N, 4]`` (``targets:
        label``); ``gt_boxes_cam`` and the camera's P2 also for the 3D centres. With
        ``n_b`` the positive anchors of frame b, ``P = mean_b max(n_b, 1)`` and
        ``Q = mean_b sum_{pos of b} c*`` (``c*`` the centerness target; ``Q = 1`` if
        below 1e-12), both averaged over the processes too (see ``sync_normalizer``),
        and the sums over the batch::

            cls        = w_cls * sum_all focal(logits, one_hot) / max(P, 1) / B
            bbox       = w_bbox * sum_pos c* (1 - GIoU(decode(d), gt)) / Q / B
            centerness = w_c * sum_pos BCE(centerness logit, c*) / max(P, 1) / B

        This is the authors' loss for B = 1 per process; for B > 1 it is what their
        B-GPU x 1-frame training optimises (shared normalisers), as for the 3D head.
        ``terms``: ``cls_2d``, ``bbox_2d``, ``centerness_2d`` (weighted, detached) and
        ``num_pos_2d``.
        """
        cfg = self.cfg
        C = self.num_classes
        cls = self._flat(out["cls"], C).float()
        box = self._flat(out["box"], 4 * C).float()
        ctr = self._flat(out["centerness"], 1).float()[..., 0]
        anchors = torch.cat(out["anchors"]).float()
        counts = [a.shape[0] for a in out["anchors"]]
        B = cls.shape[0]
        labels_all, boxes_all = [], []
        with torch.no_grad():
            for b in range(B):
                valid = batch["gt_classes"][b] > 0
                if cfg.targets == "projected":
                    gt, seen = projected_boxes_2d(batch["gt_boxes_cam"][b][valid].to(anchors),
                                                  batch["camera"].P2[b].to(anchors),
                                                  batch["camera"].input_shape[b].tolist())
                    keep = valid.nonzero()[:, 0][seen.to(valid.device)]
                    valid = torch.zeros_like(valid)
                    valid[keep] = True
                    gt = gt[seen]
                else:
                    gt = batch["gt_boxes_2d"][b][valid].to(anchors)
                lab = batch["gt_classes"][b][valid].to(anchors.device) - 1
                centre = (gt[:, :2] + gt[:, 2:]) * 0.5
                points = (project_centres(batch["gt_boxes_cam"][b][valid].to(anchors),
                                          batch["camera"].P2[b].to(anchors), centre)
                          if cfg.use_3d_center else centre)
                t_lab, t_box = self._targets(anchors, counts, gt, points, lab)
                labels_all.append(t_lab)
                boxes_all.append(t_box)
        labels, target_boxes = torch.stack(labels_all), torch.stack(boxes_all)  # [B, A]
        pos = labels < C
        num_pos = pos.sum(1).clamp(min=1).float().mean()
        P = (world_mean(num_pos) if self.sync_normalizer else num_pos).clamp(min=1.0)

        one_hot = F.one_hot(labels, C + 1)[..., :C].float()
        alpha, gamma = self.focal
        loss_cls = sigmoid_focal_loss(cls, one_hot, alpha, gamma).sum() / P / B

        pos_anchors = anchors.expand(B, -1, -1)[pos]
        pos_boxes = target_boxes[pos]
        d = box[pos].view(-1, 4, C)
        d = d.gather(2, labels[pos].view(-1, 1, 1).expand(-1, 4, 1))[..., 0]  # own class
        c_target = centerness_target(pos_anchors, pos_boxes)
        Q = c_target.sum() / B
        Q = world_mean(Q) if self.sync_normalizer else Q
        Q = torch.where(Q < 1e-12, torch.ones_like(Q), Q)
        giou = giou_aligned(self.coder.decode(pos_anchors, d), pos_boxes)
        loss_bbox = (c_target * (1.0 - giou)).sum() / Q / B
        loss_ctr = F.binary_cross_entropy_with_logits(ctr[pos], c_target,
                                                      reduction="sum") / P / B
        terms = {"cls_2d": cfg.cls_weight * loss_cls,
                 "bbox_2d": cfg.bbox_weight * loss_bbox + box.sum() * 0.0,
                 "centerness_2d": cfg.centerness_weight * loss_ctr + ctr.sum() * 0.0}
        total = terms["cls_2d"] + terms["bbox_2d"] + terms["centerness_2d"]
        report = {k: v.detach() for k, v in terms.items()}
        report["num_pos_2d"] = pos.sum(1).float().mean().detach()
        return total, report

    @torch.no_grad()
    def detect(self, out: dict[str, Any], image_shape: tuple[int, int]) -> list[dict[str, Tensor]]:
        """Per frame: ``boxes [N, 4]`` (x1, y1, x2, y2 in input-image pixels, clipped to
        ``image_shape = (H, W)``), ``scores [N]``, ``labels [N]`` (0-based).

        mmdetection's ATSS post-processing: per level the ``nms_pre`` anchors of highest
        ``max_c score_c x centerness`` (sigmoids), each decoded with the deltas of its
        best class; over the levels, every (anchor, class) with score >
        ``score_threshold`` is scored ``score x centerness``; class-wise NMS at
        ``nms_threshold``; the ``max_per_image`` best.
        """
        from mononerd.ops import nms_bev

        cfg, C = self.cfg, self.num_classes
        B = out["cls"][0].shape[0]
        frames = []
        for b in range(B):
            boxes, scores, ctrs = [], [], []
            for cls, box, ctr, anchors in zip(out["cls"], out["box"], out["centerness"],
                                              out["anchors"]):
                s = torch.sigmoid(cls[b].float()).permute(1, 2, 0).reshape(-1, C)
                c = torch.sigmoid(ctr[b].float()).reshape(-1)
                d = box[b].float().permute(1, 2, 0).reshape(-1, 4, C)
                d = d.gather(2, s.argmax(1).view(-1, 1, 1).expand(-1, 4, 1))[..., 0]
                if 0 < cfg.nms_pre < s.shape[0]:
                    top = (s * c[:, None]).max(1).values.topk(cfg.nms_pre).indices
                    s, c, d, anchors = s[top], c[top], d[top], anchors[top]
                boxes.append(self.coder.decode(anchors.float(), d, image_shape))
                scores.append(s)
                ctrs.append(c)
            boxes_b, scores_b, ctr_b = torch.cat(boxes), torch.cat(scores), torch.cat(ctrs)
            idx, lab = torch.nonzero(scores_b > cfg.score_threshold, as_tuple=True)
            box_k, score_k = boxes_b[idx], scores_b[idx, lab] * ctr_b[idx]
            # class-wise NMS in one call: shift each class far apart along x
            shift = (lab.to(box_k.dtype) * (float(image_shape[1]) + 1.0) * 4.0)[:, None]
            wh = box_k[:, 2:] - box_k[:, :2]
            rotated = torch.cat([(box_k[:, :2] + box_k[:, 2:]) * 0.5 + torch.cat(
                [shift, torch.zeros_like(shift)], 1), torch.zeros_like(shift), wh,
                torch.ones_like(shift), torch.zeros_like(shift)], dim=1)
            keep = nms_bev(rotated.contiguous(), score_k.contiguous(),
                           cfg.nms_threshold)[: cfg.max_per_image]
            frames.append({"boxes": box_k[keep], "scores": score_k[keep], "labels": lab[keep]})
        return frames
