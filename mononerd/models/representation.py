"""The NeRF-like representation (paper Sec. 3.1-3.5): image -> voxel volume, plus the
rendered RGB / depth and the rendering losses.

Data flow for a batch (KITTI sizes in brackets, B frames)::

    image [B, 3, 320, 1248] --ImageBackbone--> F_2D [B, 32, 80, 312]
      --PositionAwareFrustum (planes s [B, 72], plane_layout)--> F_P [B, 32, 72, 80, 312]
      --SDFField (f1)--> sdf [B, 72, 80, 312], V'' [B, 32, 72, 80, 312]
      --RGBField (f2)--> c [B, 3, 72, 80, 312];  density = sdf_to_density(sdf, beta)
      --volume_render--> RGB [B, 3, 320, 1248], depth [B, 320, 1248]   (L_rgb, L_depth)
      --sample_frustum at LiDAR points--> L_sdf
      --VoxelFeatures (frustum_to_voxel, tanh gate, Conv3d, pool)--> [B, 32, 5, 304, 288]

With ``fields.enabled = False`` (Table 3 (a)) F_P is sampled into the voxels directly
(no density gate, no rendering). Every fused op runs on ``ops_backend``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from mononerd.config import ModelConfig
from mononerd.models.backbone import ImageBackbone
from mononerd.models.fields import LaplaceBeta, RGBField, SDFField
from mononerd.models.frustum import PlaneLayout, PositionAwareFrustum, pixel_extent, plane_layout
from mononerd.models.layers import init_weights
from mononerd.models.losses import depth_loss, image_mask, rgb_loss, sdf_loss
from mononerd.models.rendering import render_other_view, render_own_view
from mononerd.models.voxels import VoxelFeatures
from mononerd.ops import VoxelGrid, frustum_to_voxel, sdf_to_density

__all__ = ["Representation", "voxel_grid"]


def voxel_grid(cfg: ModelConfig) -> VoxelGrid:
    v = cfg.voxel
    return VoxelGrid(x=v.x, y=v.y, z=v.z, voxel_size=v.voxel_size)


class Representation(nn.Module):
    """The representation half of MonoNeRD, built from a :class:`ModelConfig`.

    ``forward(batch)`` takes the keys ``image`` and ``camera`` (a
    :class:`mononerd.geometry.Camera`: P2; its ``input_shape`` for the losses; P3 for the
    other view), and for the losses in training ``image_raw``, ``depth``,
    ``points_rect``, ``points_mask`` (``image_right_raw`` for the other view); it returns a
    dict: ``volume`` [B, C, Z / pool_z, Y, X]; ``rgb`` [B, 3, H, W] and ``depth``
    [B, H, W] (None without fields); ``losses`` {name: weighted term} in training;
    ``bev_density`` [B, Y, X] (the voxel density summed over height) in eval;
    ``context`` [B, 512, H / 4, W / 4] (the neck's context map, input of the 2D auxiliary
    head) with ``return_context``. ``model.backbone.pretrained`` is not read here (the
    engine loads it: :func:`mononerd.engine.model.load_pretrained_backbone`).
    """

    def __init__(self, cfg: ModelConfig, *, return_context: bool = False):
        super().__init__()
        self.cfg = cfg
        self.return_context = return_context
        b, C = cfg.backbone, cfg.channels
        self.backbone = ImageBackbone(b.stem, b.widths, b.blocks, b.strides, b.dilations,
                                      b.spp_channels, b.spp_pools, b.upconv, C, b.gn_groups,
                                      recompute="backbone" in cfg.recompute)
        self.frustum = PositionAwareFrustum(C, cfg.frustum.lifting)
        f = cfg.fields
        self.sdf_field = SDFField(C, f.hidden_convs, f.softplus_beta) if f.enabled else None
        self.rgb_field = RGBField(C) if f.enabled else None
        self.grid = voxel_grid(cfg)
        self.voxels = VoxelFeatures(self.grid, C, cfg.voxel.convs, cfg.voxel.pool_z,
                                    cfg.channels_last)
        init_weights(self, C)
        self.beta = LaplaceBeta(f.beta_init, f.beta_min) if f.enabled else None

    @property
    def stride(self) -> int:
        return self.backbone.stride

    def planes(self, batch: int, device) -> PlaneLayout:
        """The batch's depth planes (jittered in training), :func:`plane_layout`."""
        fr = self.cfg.frustum
        return plane_layout(batch, fr.num_planes, fr.near, fr.far,
                            fr.jitter and self.training, device=device)

    def forward(self, batch: dict[str, Any]) -> dict[str, Any]:
        cfg, backend = self.cfg, self.cfg.ops_backend
        image, camera = batch["image"], batch["camera"]
        P2 = camera.P2
        B = image.shape[0]
        out: dict[str, Any] = {"rgb": None, "depth": None, "losses": {}}
        if self.return_context:
            feat, out["context"] = self.backbone(image, return_context=True)
        else:
            feat = self.backbone(image)                                 # [B, C, h, w]
        h, w = feat.shape[-2:]
        t, s, depth_range = self.planes(B, image.device)
        frustum = self.frustum(feat, s)                                 # [B, C, D, h, w]
        if cfg.channels_last:  # the 3D convs and the voxel sampling in channels-last-3d
            frustum = frustum.contiguous(memory_format=torch.channels_last_3d)
        image_size = pixel_extent(h, w, self.stride)
        if self.sdf_field is None:
            out["volume"] = self.voxels(frustum, None, P2, image_size, depth_range, backend)
            return out
        sdf, features = self.sdf_field(frustum)
        colour = self.rgb_field(features)
        beta = self.beta()
        bg_depth = cfg.frustum.far if cfg.render.background_depth == "far" else None
        out["rgb"], out["depth"] = render_own_view(colour, sdf, beta, t, camera, self.stride,
                                                   cfg.render.background_rgb, backend, bg_depth)
        density = sdf_to_density(sdf, beta)[:, None]                    # [B, 1, D, h, w]
        gate = density if cfg.voxel.density_gate else None
        out["volume"] = self.voxels(features, gate, P2, image_size, depth_range, backend)
        if self.training:
            out["losses"] = self._losses(batch, out, sdf, colour, density, t, image_size,
                                         depth_range)
        else:
            with torch.no_grad():
                d = frustum_to_voxel(density, P2, image_size, depth_range, self.grid,
                                     backend=backend)
                out["bev_density"] = d[:, 0].sum(dim=1)
        return out

    def _losses(self, batch, out, sdf, colour, density, t, image_size, depth_range):
        w, fr, backend = self.cfg.loss, self.cfg.frustum, self.cfg.ops_backend
        losses: dict[str, Tensor] = {}
        H, W = batch["image"].shape[-2:]
        camera = batch["camera"]
        mask = image_mask(camera.input_shape, H, W)
        if w.rgb:
            losses["rgb"] = w.rgb * rgb_loss(out["rgb"], batch["image_raw"], mask,
                                             window=w.ssim_window, sigma=w.ssim_sigma)
        if w.depth:
            losses["depth"] = w.depth * depth_loss(out["depth"], batch["depth"], fr.near, fr.far)
        if w.sdf:
            pts = batch["points_rect"][..., :3]
            losses["sdf"] = w.sdf * sdf_loss(sdf, pts, batch["points_mask"], camera,
                                             image_size, depth_range, backend)
        if self.cfg.render.other_view and w.right_rgb:
            rgb_r, _ = render_other_view(colour, density, t, camera,
                                         image_size, depth_range, self.stride,
                                         self.cfg.render.background_rgb, backend)
            losses["right_rgb"] = w.right_rgb * rgb_loss(rgb_r, batch["image_right_raw"], mask,
                                                         window=w.ssim_window, sigma=w.ssim_sigma)
        return losses
