"""The built-in LiDAR teacher of feature imitation: LIGA-Stereo's LiDAR detector
(``SECONDNet`` with ``VoxelBackBone4xNoFinalBnReLU``, the one its KITTI stereo config
imitates) on the student's voxel grid, with dense 3D convolutions instead of spconv.

Data flow (KITTI sizes in brackets; grid and widths from the config)::

    points_rect [B, P, 4] (camera-rect, + reflectance), points_mask [B, P]
      --pseudo-LiDAR (z, -x, -y), mean per voxel of the student's grid-->
        [B, F, Z, Y, X]   (F = point_features: x, y, z (+ reflectance); [B, 3, 20, 304, 288])
      --stages: per stage i, blocks_i x (3x3x3 conv (no bias) + BatchNorm3d + ReLU), the
        first with stride (z_strides_i, 1, 1)-->  [B, widths[-1], Z / pool_z, Y, X]
      --1x1x1 conv (no bias, no norm, no ReLU) to model.channels--> volume
        [B, C, Z / pool_z, Y, X]  ([B, 32, 5, 304, 288]: the student's ``volume``)
      --height compression + BEVBackbone (mononerd.models.bev)--> bev [B, bev.channels, Y, X]
      --AnchorHead (mononerd.models.head)--> losses / detections

The voxel mean: every valid point (``points_mask``) inside the grid adds its features to
its voxel; a voxel's input is the sum over its points divided by their count (0 for an
empty voxel), as LIGA's ``MeanVFE``. The coordinates are absolute (pseudo-LiDAR metres,
LIGA's ``absolute_coordinates_encoding``).

Where this differs from LIGA's teacher, and why:

- Grid: LIGA voxelises at 0.05 x 0.05 x 0.1 m (at most 5 points per voxel, at most 16,000
  voxels in training) and its sparse backbone reaches 0.2 m by two stride-2 convs in x, y
  (and three in z: 41 -> 21 -> 11 -> 5). Here the points are averaged directly on the
  student's grid (0.2 m for KITTI, every point counted) and the stages only stride along
  the height (20 -> 10 -> 5 at the default ``z_strides``), so the volume lies on the
  student's grid by construction, without resampling. The price: no sub-0.2 m detail in
  the input (the mean position within the voxel keeps some of it).
- Dense convolutions: spconv cannot be installed here. ``SubMConv3d`` computes only at
  occupied voxels and keeps the sparsity pattern; a dense ``Conv3d`` computes everywhere,
  so features spread into empty voxels (each 3x3x3 layer by one voxel) and BatchNorm's
  statistics include the empty voxels (spconv's ``BatchNorm1d`` sees occupied ones only).
  The layer counts, widths and BatchNorm settings (eps 1e-3, momentum 0.01 at the
  defaults) are LIGA's: stages of (1, 1, 3, 3, 3) layers of widths (16, 16, 32, 64, 64).
- The final layer: LIGA's released imitation teacher ends in a 1x1 conv 64 -> 32 without
  BatchNorm and ReLU (``VoxelBackBone4xNoFinalBnReLU``); so does this one.
- Augmentation: LIGA trains its teacher with GT sampling, flips, rotation and scaling of
  the point cloud; this project's training data has no augmentation, for the student or
  for this teacher.
- Initialisation: PyTorch's defaults for the 3D convs and the BEV backbone (the
  student's BEV backbone also keeps them); the anchor head initialises itself.
- Points: only those of the batch (``points_rect``, in the camera's field of view when
  ``data.fov_points``, as LIGA's ``FOV_POINTS_ONLY``).

Outputs: training mode ``{"loss", "losses": {"cls", "loc", "dir", "iou"}}`` (the anchor
head's terms; ``model.loss.cls/loc/dir/iou`` weights); eval mode MonoNeRD's format
(``detections``: boxes, scores, labels; ``depth``, ``rgb`` and ``bev_density`` None) plus
``bev`` and ``volume``. With ``features_only`` set (the imitation teacher of
:func:`mononerd.engine.model.checkpoint_teacher`) the forward stops after the BEV
backbone and returns ``{"bev", "volume"}``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from mononerd.config import Config
from mononerd.models.bev import BEVBackbone
from mononerd.models.head import AnchorHead
from mononerd.ops import VoxelGrid

__all__ = ["LidarTeacher", "mean_voxel_features"]


def mean_voxel_features(points_rect: Tensor, points_mask: Tensor, grid: VoxelGrid,
                        num_features: int = 3) -> Tensor:
    """Mean point features per voxel: ``[B, F, Z, Y, X]`` (0 in empty voxels).

    ``points_rect [B, P, >= F]`` in camera-rect (x right, y down, z forward; column 3 the
    reflectance), ``points_mask [B, P]`` (bool). Each point becomes pseudo-LiDAR
    ``(z, -x, -y)`` and falls into the voxel ``floor((p - lo) / size)`` of ``grid`` when
    inside it; its features are those three coordinates (+ the reflectance for F = 4).
    """
    if points_rect.dim() != 3 or points_rect.shape[-1] < max(num_features, 3):
        raise ValueError(f"mean_voxel_features: points_rect must be [B, P, >= {num_features}], "
                         f"got {tuple(points_rect.shape)}")
    if points_mask.shape != points_rect.shape[:2]:
        raise ValueError(f"mean_voxel_features: points_mask {tuple(points_mask.shape)} must be "
                         f"[B, P] = {tuple(points_rect.shape[:2])}")
    B = points_rect.shape[0]
    NZ, NY, NX = grid.shape
    p = points_rect.float()
    xyz = torch.stack([p[..., 2], -p[..., 0], -p[..., 1]], dim=-1)         # pseudo-LiDAR
    feats = torch.cat([xyz, p[..., 3:num_features]], dim=-1)                # [B, P, F]
    lo = xyz.new_tensor([grid.x[0], grid.y[0], grid.z[0]])
    size = xyz.new_tensor(grid.voxel_size)
    idx = torch.floor((xyz - lo) / size).long()                            # [B, P, 3]
    dims = torch.tensor([NX, NY, NZ], device=idx.device)
    inside = points_mask.bool() & ((idx >= 0) & (idx < dims)).all(-1)
    b = torch.arange(B, device=idx.device)[:, None].expand_as(inside)
    flat = ((b * NZ + idx[..., 2]) * NY + idx[..., 1]) * NX + idx[..., 0]
    flat, f = flat[inside], feats[inside]
    F = feats.shape[-1]
    total = feats.new_zeros(B * NZ * NY * NX, F).index_add_(0, flat, f)
    ones = torch.ones_like(flat, dtype=f.dtype)
    count = feats.new_zeros(B * NZ * NY * NX).index_add_(0, flat, ones)
    mean = total / count.clamp(min=1.0)[:, None]
    return mean.reshape(B, NZ, NY, NX, F).permute(0, 4, 1, 2, 3).contiguous()


def _block(cin: int, cout: int, z_stride: int, eps: float, momentum: float) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv3d(cin, cout, 3, stride=(z_stride, 1, 1), padding=1, bias=False),
        nn.BatchNorm3d(cout, eps=eps, momentum=momentum),
        nn.ReLU(inplace=True),
    )


class LidarTeacher(nn.Module):
    """The LiDAR detector of ``cfg`` (``model.kind: lidar_teacher``; see the module
    docstring for the layers, the outputs and where it differs from LIGA's teacher).

    Needs the batch keys ``points_rect``, ``points_mask`` (the LiDAR points), in training
    ``gt_boxes_lidar`` / ``gt_classes``.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        m = cfg.model
        t = m.lidar_teacher
        v = m.voxel
        self.grid = VoxelGrid(x=v.x, y=v.y, z=v.z, voxel_size=v.voxel_size)
        nz, ny, nx = self.grid.shape
        out_z = nz
        for s in t.z_strides:
            out_z = (out_z - 1) // s + 1
        if out_z != nz // v.pool_z:
            raise ValueError(f"LidarTeacher: the grid's {nz} heights give {out_z} after the "
                             f"z_strides {tuple(t.z_strides)}, the student's volume has "
                             f"{nz} // pool_z = {nz // v.pool_z}; choose a height range with "
                             f"a multiple of {v.pool_z} voxels")
        stages, cin = [], t.point_features
        for width, blocks, zs in zip(t.widths, t.blocks, t.z_strides):
            layers = [_block(cin, width, zs, t.norm_eps, t.norm_momentum)]
            layers += [_block(width, width, 1, t.norm_eps, t.norm_momentum)
                       for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*layers))
            cin = width
        self.stages = nn.Sequential(*stages)
        self.conv_out = nn.Conv3d(cin, m.channels, 1, bias=False)
        self.bev = BEVBackbone(m.channels * (nz // v.pool_z), m.bev.channels, m.bev.gn)
        self.head = AnchorHead.from_config(m, m.bev.channels, (ny, nx))
        self.features_only = False

    def features(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        """``{"volume": [B, C, Z / pool_z, Y, X], "bev": [B, bev.channels, Y, X]}``."""
        if "points_rect" not in batch or "points_mask" not in batch:
            raise ValueError("LidarTeacher: the batch has no LiDAR points (points_rect / "
                             "points_mask): the split needs its velodyne/ folder")
        x = mean_voxel_features(batch["points_rect"], batch["points_mask"], self.grid,
                                self.cfg.model.lidar_teacher.point_features)
        volume = self.conv_out(self.stages(x))
        return {"volume": volume, "bev": self.bev(volume)}

    def forward(self, batch: dict[str, Any]) -> dict[str, Any]:
        feats = self.features(batch)
        if self.features_only:
            return feats
        preds = self.head(feats["bev"])
        if self.training:
            total, terms = self.head.loss(preds, batch["gt_boxes_lidar"], batch["gt_classes"])
            losses = {k: v for k, v in terms.items() if k in ("cls", "loc", "dir", "iou")}
            return {"loss": total, "losses": losses}
        return {"detections": self.head.detect(preds), "depth": None, "rgb": None,
                "bev_density": None, **feats}
