"""MonoNeRD (Xu et al., ICCV 2023): the whole detector.

:class:`Representation` (image -> NeRF-like frustum -> voxel volume, rendering losses),
:class:`BEVBackbone` (height compression, BEV conv, hourglass) and :class:`AnchorHead`
(anchors, targets, losses, post-processing), assembled from one :class:`Config`.

``model(batch)`` takes :func:`mononerd.data.collate_kitti`'s batch (on the model's
device; see :meth:`MonoNeRD.forward` for the keys and outputs).
"""

from __future__ import annotations

from typing import Any, Optional

import torch
from torch import nn

from mononerd.config import Config
from mononerd.models.aux2d import Aux2DHead
from mononerd.models.bev import BEVBackbone
from mononerd.models.head import AnchorHead
from mononerd.models.imitation import FeatureImitation, inbox_mask
from mononerd.models.representation import Representation

__all__ = ["MonoNeRD", "count_parameters"]


class MonoNeRD(nn.Module):
    """The detector of ``cfg`` (a :class:`mononerd.config.Config`).

    Training mode: ``model(batch)`` -> ``{"loss": scalar, "losses": {name: detached
    weighted term}}`` with the rendering terms (``rgb``, ``depth``, ``sdf``, and
    ``right_rgb`` with the other view) and the detection terms (``cls``, ``loc``,
    ``dir``, ``iou``); ``loss`` is their sum. Needs the batch keys ``image``, ``camera``,
    ``gt_boxes_lidar``, ``gt_classes`` and those of :class:`Representation` (the
    engine's training dataset drops boxes with truncation >= ``data.max_truncation``,
    :func:`mononerd.engine.datasets.build_dataset`).

    Eval mode: ``{"detections": [per frame {"boxes_lidar" [N, 7], "scores" [N],
    "labels" [N] (0-based into ``data.classes``)}], "depth" [B, H, W], "rgb" [B, 3, H, W]
    (rendered at the input resolution; None without the fields), "bev_density"
    [B, Y, X]}``; :func:`mononerd.data.kitti_output.kitti_lines` writes a frame's
    detections as KITTI label lines in the original image.

    Feature imitation of a LiDAR teacher (LIGA-Stereo; optional, on when
    ``model.loss.imitation > 0``): ``teacher`` is any module, with its weights loaded by
    the user, whose ``teacher(batch)`` returns ``{"bev": [B, bev.channels, Y, X],
    "volume": [B, channels, Z / pool_z, Y, X]}`` on this model's grid; it runs without
    gradients and is not part of this model's parameters or state dict. Both student
    features pass a 1x1 adapter and are regressed onto the teacher's inside the GT boxes
    (:class:`mononerd.models.imitation.FeatureImitation`); the term is ``imitation``.
    Without a teacher the adapters are still built (so such a checkpoint loads for eval
    and inference, which do not use them); training then raises.

    The 2D auxiliary head (optional, on when ``model.loss.aux_2d > 0``;
    :mod:`mononerd.models.aux2d`): ATSS 2D detection on the neck's context map, trained
    on the 2D boxes of the projected ``gt_boxes_cam`` (or on ``gt_boxes_2d``:
    ``model.aux_2d.targets``; ``gt_boxes_cam`` and the camera's P2 also for the 3D centres);
    its loss is the term ``aux_2d`` and eval adds ``"detections_2d"``: per frame
    ``boxes [N, 4]`` (x1, y1, x2, y2 in input-image pixels), ``scores``, ``labels``.
    """

    def __init__(self, cfg: Config, teacher: Optional[nn.Module] = None):
        super().__init__()
        self.cfg = cfg
        m = cfg.model
        self.representation = Representation(m, return_context=m.loss.aux_2d > 0)
        nz, ny, nx = self.representation.grid.shape
        self.bev = BEVBackbone(m.channels * (nz // m.voxel.pool_z), m.bev.channels, m.bev.gn)
        self.head = AnchorHead.from_config(m, m.bev.channels, (ny, nx))
        self.class_names = tuple(cfg.data.classes)
        self._teacher = [teacher.eval().requires_grad_(False)] if teacher is not None else []
        if m.loss.imitation:
            self.imitation_bev = FeatureImitation(m.bev.channels, 2)
            self.imitation_volume = FeatureImitation(m.channels, 3)
        self.aux_2d: Optional[Aux2DHead] = None
        if m.loss.aux_2d:
            self.aux_2d = Aux2DHead(m.aux_2d, len(self.class_names),
                                    self.representation.backbone.neck.context_channels,
                                    self.representation.stride, m.loss.focal_alpha,
                                    m.loss.focal_gamma)

    def forward(self, batch: dict[str, Any]) -> dict[str, Any]:
        rep = self.representation(batch)
        bev = self.bev(rep["volume"])
        preds = self.head(bev)
        aux = self.aux_2d(rep["context"]) if self.aux_2d is not None else None
        if self.training:
            det_total, det_terms = self.head.loss(preds, batch["gt_boxes_lidar"],
                                                  batch["gt_classes"])
            losses = dict(rep["losses"])
            if self.cfg.model.loss.imitation:
                if not self._teacher:
                    raise ValueError("MonoNeRD: training with model.loss.imitation > 0 needs "
                                     "a teacher module (MonoNeRD(cfg, teacher=...), or "
                                     "mononerd train --teacher MODULE:NAME)")
                losses["imitation"] = self.cfg.model.loss.imitation * self._imitation(
                    batch, bev, rep["volume"])
            if aux is not None:
                losses["aux_2d"] = self.cfg.model.loss.aux_2d * self.aux_2d.loss(aux, batch)[0]
            terms = {k: v.detach() for k, v in losses.items()}
            terms.update({k: v for k, v in det_terms.items() if k in ("cls", "loc", "dir", "iou")})
            loss = det_total + sum(losses.values(), torch.zeros((), device=det_total.device))
            return {"loss": loss, "losses": terms}
        out = {"detections": self.head.detect(preds), "depth": rep["depth"], "rgb": rep["rgb"],
               "bev_density": rep.get("bev_density")}
        if aux is not None:
            out["detections_2d"] = self.aux_2d.detect(aux, tuple(batch["image"].shape[-2:]))
        return out


    def _imitation(self, batch: dict[str, Any], bev: torch.Tensor,
                   volume: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            target = self._teacher[0](batch)
        mask = inbox_mask(self.head.bev_centres, batch["gt_boxes_lidar"], batch["gt_classes"] > 0)
        return (self.imitation_bev(bev, target["bev"], mask)
                + self.imitation_volume(volume, target["volume"], mask))


def count_parameters(model: MonoNeRD) -> dict[str, int]:
    """Trainable parameters per component (the names of the reference notes)."""
    r = model.representation

    def n(mod) -> int:
        return 0 if mod is None else sum(p.numel() for p in mod.parameters() if p.requires_grad)

    counts = {"backbone": n(r.backbone.resnet), "neck": n(r.backbone.neck),
              "frustum": n(r.frustum), "f1": n(r.sdf_field), "f2": n(r.rgb_field),
              "beta": n(r.beta), "voxel_conv": n(r.voxels), "bev": n(model.bev),
              "head": n(model.head)}
    if model.aux_2d is not None:
        counts["aux_2d"] = n(model.aux_2d)
    counts["total"] = sum(counts.values())
    return counts


