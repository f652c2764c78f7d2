"""MonoNeRD (Xu et al., ICCV 2023): the whole detector.

:class:`Representation` (image -> NeRF-like frustum -> voxel volume, rendering losses),
:class:`BEVBackbone` (height compression, BEV conv, hourglass) and :class:`AnchorHead`
(anchors, targets, losses, post-processing), assembled from one :class:`Config`.

``model(batch)`` takes :func:`mononerd.data.collate_kitti`'s batch (on the model's
device; see :meth:`MonoNeRD.forward` for the keys and outputs).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from mononerd.config import Config
from mononerd.models.bev import BEVBackbone
from mononerd.models.head import AnchorHead, kitti_lines
from mononerd.models.representation import Representation

__all__ = ["MonoNeRD", "count_parameters"]


class MonoNeRD(nn.Module):
    """The detector of ``cfg`` (a :class:`mononerd.config.Config`).

    Training mode: ``model(batch)`` -> ``{"loss": scalar, "losses": {name: detached
    weighted term}}`` with the rendering terms (``rgb``, ``depth``, ``sdf``, and
    ``right_rgb`` with the other view) and the detection terms (``cls``, ``loc``,
    ``dir``, ``iou``); ``loss`` is their sum. Needs the batch keys ``image``, ``P2``,
    ``gt_boxes_lidar``, ``gt_classes`` and those of :class:`Representation` (the
    engine's training dataset drops boxes with truncation >= ``data.max_truncation``,
    :func:`mononerd.engine.data.build_dataset`).

    Eval mode: ``{"detections": [per frame {"boxes_lidar" [N, 7], "scores" [N],
    "labels" [N] (0-based into ``data.classes``), "kitti_lines" list[str]}],
    "depth" [B, H, W], "rgb" [B, 3, H, W] (rendered at the input resolution; None
    without the fields), "bev_density" [B, Y, X]}``. ``kitti_lines`` need ``crop``,
    ``scale`` and ``image_shape`` in the batch (the camera of each sample).
    """

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        m = cfg.model
        self.representation = Representation(m)
        nz, ny, nx = self.representation.grid.shape
        self.bev = BEVBackbone(m.channels * (nz // m.voxel.pool_z), m.bev.channels, m.bev.gn)
        self.head = AnchorHead(m.head, m.loss, m.voxel, m.bev.channels, (ny, nx))
        self.class_names = tuple(cfg.data.classes)

    def forward(self, batch: dict[str, Any]) -> dict[str, Any]:
        rep = self.representation(batch)
        preds = self.head(self.bev(rep["volume"]))
        if self.training:
            det_total, det_terms = self.head.loss(preds, batch["gt_boxes_lidar"],
                                                  batch["gt_classes"])
            terms = {k: v.detach() for k, v in rep["losses"].items()}
            terms.update({k: v for k, v in det_terms.items() if k in ("cls", "loc", "dir", "iou")})
            loss = det_total + sum(rep["losses"].values(), torch.zeros((), device=det_total.device))
            return {"loss": loss, "losses": terms}
        dets = self.head.detect(preds)
        for b, det in enumerate(dets):
            det["kitti_lines"] = kitti_lines(det["boxes_lidar"], det["scores"], det["labels"],
                                             self.class_names, batch["P2"][b], batch["crop"][b],
                                             batch["scale"][b], batch["image_shape"][b])
        return {"detections": dets, "depth": rep["depth"], "rgb": rep["rgb"],
                "bev_density": rep.get("bev_density")}


def count_parameters(model: MonoNeRD) -> dict[str, int]:
    """Trainable parameters per component (the names of the reference notes)."""
    r = model.representation

    def n(mod) -> int:
        return 0 if mod is None else sum(p.numel() for p in mod.parameters() if p.requires_grad)

    counts = {"backbone": n(r.backbone.resnet), "neck": n(r.backbone.neck),
              "frustum": n(r.frustum), "f1": n(r.sdf_field), "f2": n(r.rgb_field),
              "beta": n(r.beta), "voxel_conv": n(r.voxels), "bev": n(model.bev),
              "head": n(model.head)}
    counts["total"] = sum(counts.values())
    return counts


