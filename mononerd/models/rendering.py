r"""Volume rendering of the frustum (paper Sec. 3.3, Eqs. 3, 4, 11, 12).

Own view (the left camera): with D planes at depths t_k (boundaries t [B, D + 1]) and
the pixel's ray norm :math:`r = \lVert K^{-1}[u, v, 1]^T\rVert`
(:meth:`mononerd.geometry.Camera.ray_norms`),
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

from mononerd.geometry import Camera
from mononerd.ops import sample_frustum, volume_render

__all__ = ["render_own_view", "render_other_view", "upsample"]


def upsample(x: Tensor, stride: int) -> Tensor:
    """Bilinear x``stride`` with align_corners=True ([B, C, h, w] -> [B, C, h s, w s])."""
    return F.interpolate(x, scale_factor=float(stride), mode="bilinear", align_corners=True)


def render_own_view(rgb: Tensor, sdf: Tensor, beta: Tensor, t: Tensor, camera: Camera,
                    stride: int, background: float = 1.0,
                    backend: str = "auto", bg_depth=None) -> tuple[Tensor, Tensor]:
    """rgb [B, 3, D, h, w], sdf [B, D, h, w], beta (0-dim), t [B, D + 1], the batch's
    camera (its left view) -> rendered RGB [B, 3, h s, w s] and depth [B, h s, w s] at
    the input resolution. ``bg_depth``: the background depth (a number; None: the last
    boundary t[:, D])."""
    h, w = sdf.shape[-2:]
    out = volume_render(rgb, t, camera.ray_norms(h, w, stride).to(sdf.dtype), sdf=sdf,
                        beta=beta, bg_value=background, bg_depth=bg_depth, backend=backend)
    return upsample(out.values, stride), upsample(out.depth[:, None], stride)[:, 0]


def render_other_view(rgb: Tensor, density: Tensor, t: Tensor, camera: Camera,
                      image_size: tuple[float, float], depth_range: tuple[float, float],
                      stride: int, background: float = 1.0,
                      backend: str = "auto") -> tuple[Tensor, Tensor]:
    """Render the left frustum (rgb [B, 3, D, h, w], density [B, 1, D, h, w]) as seen by
    the camera's right view (P3) -> RGB [B, 3, H, W] and depth [B, H, W]. The right
    camera's feature pixels at the plane depths ``t[:, :-1]`` are
    :meth:`Camera.unproject`-ed, sampled in the left frustum (``image_size``,
    ``depth_range``: :func:`mononerd.ops.sample_frustum`'s) and composited."""
    B, _, D, h, w = rgb.shape
    pts = camera.unproject(t[:, :-1], h, w, stride, view="right").to(rgb.dtype)
    both = torch.cat([rgb, density], dim=1)
    s = sample_frustum(both, pts, camera.P2, image_size, depth_range, backend=backend)
    s = s.reshape(B, 4, D, h, w)
    out = volume_render(s[:, :3], t, camera.ray_norms(h, w, stride, "right").to(rgb.dtype),
                        density=s[:, 3].clamp_min(0.0), bg_value=background, backend=backend)
    return upsample(out.values, stride), upsample(out.depth[:, None], stride)[:, 0]
