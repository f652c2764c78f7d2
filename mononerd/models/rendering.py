r"""Volume rendering of the frustum (paper Sec. 3.3, Eqs. 3, 4, 11, 12).

Own view (the left camera): with D planes at depths t_k (boundaries t [B, D + 1]) and
the pixel's ray norm :math:`r = \lVert K^{-1}[u, v, 1]^T\rVert`,
:math:`\delta_k = (t_{k+1} - t_k) r`, :math:`T_k = \exp(-\sum_{j<k}\sigma_j\delta_j)`,
:math:`w_k = T_k (1 - e^{-\sigma_k\delta_k})`; the rendered colour is
:math:`\sum_k w_k c_k + (1 - \sum_k w_k)\,\mathrm{white}` and the rendered depth
:math:`\sum_k w_k \tfrac{t_k + t_{k+1}}{2} + (1 - \sum_k w_k)\,d_{bg}` with the background
depth :math:`d_{bg}` = ``frustum.far`` (``render.background_depth: far``, the authors') or
the last boundary :math:`t_D` (``last_boundary``: in training jittered up to half a bin
below the far plane).
Both are computed at feature resolution by :func:`mononerd.ops.volume_render` (the
density from the SDF inside the fused op) and upsampled x4 bilinearly with
align_corners=True to the input size, as the authors do.

Other view (the right camera, paper Fig. 5): the right camera's feature pixels at the
same depth planes are unprojected with P3, and colour and density are sampled
trilinearly at those points in the left frustum (:func:`mononerd.ops.sample_frustum`),
then composited with the right camera's ray spacing.

Feature pixel (i, j) is image pixel (stride i, stride j) (the neck keeps every 4th pixel).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from mononerd.ops import sample_frustum, volume_render

__all__ = ["pixel_rays", "ray_norms", "render_own_view", "render_other_view", "upsample"]


def pixel_rays(proj: Tensor, h: int, w: int, stride: int) -> Tensor:
    """M^-1 [u, v, 1] for feature pixel (i, j) at image pixel (u, v) = (stride j, stride i),
    with M = proj[:, :, :3]: [B, h, w, 3] (z component 1 for a rectified camera)."""
    B = proj.shape[0]
    v, u = torch.meshgrid(torch.arange(h, dtype=proj.dtype, device=proj.device) * stride,
                          torch.arange(w, dtype=proj.dtype, device=proj.device) * stride,
                          indexing="ij")
    q = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(1, h * w, 3).expand(B, -1, -1)
    rays = torch.linalg.solve(proj[:, :, :3], q.transpose(1, 2)).transpose(1, 2)
    return rays.reshape(B, h, w, 3)


def ray_norms(proj: Tensor, h: int, w: int, stride: int) -> Tensor:
    """||K^-1 [u, v, 1]|| per feature pixel, [B, h, w] (turns depth spacing into distance)."""
    return torch.linalg.vector_norm(pixel_rays(proj, h, w, stride), dim=-1)


def upsample(x: Tensor, stride: int) -> Tensor:
    """Bilinear x``stride`` with align_corners=True ([B, C, h, w] -> [B, C, h s, w s])."""
    return F.interpolate(x, scale_factor=float(stride), mode="bilinear", align_corners=True)


def render_own_view(rgb: Tensor, sdf: Tensor, beta: Tensor, t: Tensor, proj: Tensor,
                    stride: int, background: float = 1.0,
                    backend: str = "auto", bg_depth=None) -> tuple[Tensor, Tensor]:
    """rgb [B, 3, D, h, w], sdf [B, D, h, w], beta (0-dim), t [B, D + 1], proj (P2) [B, 3, 4]
    -> rendered RGB [B, 3, h s, w s] and depth [B, h s, w s] at the input resolution.
    ``bg_depth``: the background depth (a number; None: the last boundary t[:, D])."""
    h, w = sdf.shape[-2:]
    out = volume_render(rgb, t, ray_norms(proj, h, w, stride).to(sdf.dtype), sdf=sdf,
                        beta=beta, bg_value=background, bg_depth=bg_depth, backend=backend)
    return upsample(out.values, stride), upsample(out.depth[:, None], stride)[:, 0]


def other_view_points(proj_other: Tensor, planes: Tensor, h: int, w: int,
                      stride: int) -> Tensor:
    """Camera-frame points [B, D h w, 3] of the other camera's feature pixels at the
    camera depths ``planes`` [B, D] (plane-major order)."""
    M, p = proj_other[:, :, :3], proj_other[:, :, 3]
    rays = pixel_rays(proj_other, h, w, stride)                       # [B, h, w, 3], M^-1 q
    off = torch.linalg.solve(M, p[..., None])[..., 0]                 # M^-1 p  [B, 3]
    # X = lambda M^-1 q - M^-1 p with X_z = depth
    lam = (planes[:, :, None, None] + off[:, None, None, None, 2]) / rays[:, None, ..., 2]
    pts = lam[..., None] * rays[:, None] - off[:, None, None, None, :]
    return pts.reshape(proj_other.shape[0], -1, 3)


def render_other_view(rgb: Tensor, density: Tensor, t: Tensor, proj: Tensor,
                      proj_other: Tensor, image_size: tuple[float, float],
                      depth_range: tuple[float, float], stride: int, background: float = 1.0,
                      backend: str = "auto") -> tuple[Tensor, Tensor]:
    """Render the left frustum (rgb [B, 3, D, h, w], density [B, 1, D, h, w]) as seen by
    the camera ``proj_other`` (P3) -> RGB [B, 3, H, W] and depth [B, H, W]."""
    B, _, D, h, w = rgb.shape
    pts = other_view_points(proj_other, t[:, :-1], h, w, stride).to(rgb.dtype)
    both = torch.cat([rgb, density], dim=1)
    s = sample_frustum(both, pts, proj, image_size, depth_range, backend=backend)
    s = s.reshape(B, 4, D, h, w)
    out = volume_render(s[:, :3], t, ray_norms(proj_other, h, w, stride).to(rgb.dtype),
                        density=s[:, 3].clamp_min(0.0), bg_value=background, backend=backend)
    return upsample(out.values, stride), upsample(out.depth[:, None], stride)[:, 0]
