r"""Voxel features (paper Sec. 3.4, "Voxel Features Generation").

Every voxel centre of the regular grid (pseudo-LiDAR frame: x forward, y left, z up)
is projected with P2 and the frustum features V'' and the density are sampled there
trilinearly (:func:`mononerd.ops.frustum_to_voxel`, fused): :math:`V_{3d} = V''
\tanh(\sigma)`, zero outside the frustum. Then Conv3d(C, C, 3) + ReLU (``convs``
times; the authors' ``rpn3d_convs``: bias, no norm) and AvgPool3d((4, 1, 1)) over the
height: [B, C, Z, Y, X] -> [B, C, Z / 4, Y, X].

Sampling coordinates, consistent with the frustum actually built (the authors' code
is not, see below): the op's ``image_size`` and ``depth_range`` are the frustum's
(:func:`~mononerd.models.frustum.pixel_extent`,
:func:`~mononerd.models.frustum.plane_layout`: column j is image column ``stride j``,
plane k is at depth t_k). The authors normalise u by the padded
image width (1247 instead of 1245 at KITTI size) and map plane k to k/71 of [near,
far] while it sits at k/72 (0.8 m apart at the far end). In training, the stratified
jitter moves each plane by up to half a bin; the voxels are sampled at the
un-jittered plane depths (as the authors do).
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

from mononerd.ops import VoxelGrid, frustum_to_voxel

__all__ = ["VoxelFeatures"]


class VoxelFeatures(nn.Module):
    """Frustum features [B, C, D, h, w] (+ density [B, 1, D, h, w]) -> pooled voxel
    volume [B, C, Z / pool_z, Y, X]."""

    def __init__(self, grid: VoxelGrid, channels: int = 32, convs: int = 1, pool_z: int = 4,
                 channels_last: bool = False):
        super().__init__()
        self.grid = grid
        layers: list[nn.Module] = []
        for _ in range(convs):
            layers += [nn.Conv3d(channels, channels, 3, 1, 1), nn.ReLU()]
        self.convs = nn.Sequential(*layers)
        self.pool = nn.AvgPool3d((pool_z, 1, 1), stride=(pool_z, 1, 1))
        self.channels_last = channels_last

    def sample(self, features: Tensor, density: Optional[Tensor], proj: Tensor,
               image_size, depth_range, backend: str = "auto") -> Tensor:
        """V_3d [B, C, Z, Y, X] (before the convs)."""
        if self.channels_last:
            features = features.contiguous(memory_format=torch.channels_last_3d)
        return frustum_to_voxel(features, proj, image_size, depth_range, self.grid,
                                density=density, backend=backend)

    def forward(self, features: Tensor, density: Optional[Tensor], proj: Tensor,
                image_size, depth_range, backend: str = "auto") -> Tensor:
        v = self.sample(features, density, proj, image_size, depth_range, backend)
        fmt = torch.channels_last_3d if self.channels_last else torch.contiguous_format
        return self.pool(self.convs(v.contiguous(memory_format=fmt)))
