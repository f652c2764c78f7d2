r"""Rendering losses (paper Sec. 3.5, "Loss Function") and SSIM.

Every loss is computed per batch item and averaged over the batch, so a batch of B
frames gives the mean of the B single-frame losses (and their mean gradient).

- RGB: :math:`L_{rgb} = \mathrm{smoothL1}(\hat I, I) + (1 - \mathrm{SSIM}(\hat I, I))`
  (smooth-L1 with beta 1, which for images in [0, 1] is half the squared error; SSIM
  with an 11 x 11 Gaussian window, sigma 1.5, C1 = 0.01^2, C2 = 0.03^2, zero padding),
  against the image in [0, 1] at the input resolution, over the image part of the
  input (the zero padding to a multiple of 32 is left out).
- Depth: smooth-L1 (beta 1) between the rendered depth and the sparse LiDAR depth map,
  over the pixels whose LiDAR depth lies in the open interval (near, far).
- SDF: :math:`L_{sdf} = \mathrm{mean}(s(p)^2)` over the LiDAR points p inside the
  frustum (image part and depth range), s sampled trilinearly from the SDF volume
  (:func:`mononerd.ops.sample_frustum`). The authors average over all points, counting
  points outside the frustum as zeros; the mean over the valid points is the intent.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from mononerd.geometry import Camera
from mononerd.ops import sample_frustum

__all__ = ["depth_loss", "gaussian_window", "image_mask", "rgb_loss", "sdf_loss", "ssim",
           "points_in_frustum"]


def gaussian_window(window: int = 11, sigma: float = 1.5, dtype=torch.float32,
                    device=None) -> Tensor:
    """Normalised 1-D Gaussian [window] centred on window // 2."""
    x = torch.arange(window, dtype=torch.float64) - window // 2
    g = torch.exp(-(x * x) / (2.0 * sigma * sigma))
    return (g / g.sum()).to(dtype=dtype, device=device)


def ssim(x: Tensor, y: Tensor, *, window: int = 11, sigma: float = 1.5,
         reduction: str = "mean") -> Tensor:
    """Structural similarity of images x, y [B, C, H, W] in [0, 1].

    Local means, variances and covariance are Gaussian-weighted (``window`` x
    ``window``, ``sigma``; zero padding of window // 2, as the authors' SSIM), with
    C1 = 0.01^2 and C2 = 0.03^2. ``reduction``: "mean" (a scalar), "none" (the
    per-pixel map [B, C, H, W]).
    """
    if x.dim() != 4 or x.shape != y.shape:
        raise ValueError(f"ssim: x and y must be [B, C, H, W] of one shape, got "
                         f"{tuple(x.shape)} and {tuple(y.shape)}")
    if reduction not in ("mean", "none"):
        raise ValueError(f"ssim: reduction must be 'mean' or 'none', got {reduction!r}")
    C = x.shape[1]
    g = gaussian_window(window, sigma, x.dtype, x.device)
    pad = window // 2

    def blur(z: Tensor) -> Tensor:  # separable Gaussian, per channel
        z = F.conv2d(z, g.view(1, 1, 1, -1).expand(C, 1, 1, window), padding=(0, pad), groups=C)
        return F.conv2d(z, g.view(1, 1, -1, 1).expand(C, 1, window, 1), padding=(pad, 0), groups=C)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    m = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return m.mean() if reduction == "mean" else m


def image_mask(input_shape: Tensor, H: int, W: int) -> Tensor:
    """[B, 1, H, W] bool: the image part (rows < input_shape[:, 0], cols < input_shape[:, 1])."""
    rows = torch.arange(H, device=input_shape.device)[None, :, None] < input_shape[:, 0, None, None]
    cols = torch.arange(W, device=input_shape.device)[None, None, :] < input_shape[:, 1, None, None]
    return (rows & cols)[:, None]


def _masked_item_mean(values: Tensor, mask: Tensor) -> Tensor:
    """mean over the batch of (per-item mean of ``values`` where ``mask``; 0 if none)."""
    B = values.shape[0]
    m = mask.expand_as(values).reshape(B, -1).to(values.dtype)
    v = values.reshape(B, -1)
    return ((v * m).sum(1) / m.sum(1).clamp_min(1.0)).mean()


def rgb_loss(pred: Tensor, target: Tensor, mask: Optional[Tensor] = None, *, window: int = 11,
             sigma: float = 1.5) -> Tensor:
    """smooth-L1 + (1 - SSIM) over ``mask`` [B, 1, H, W] (default: all pixels)."""
    if mask is None:
        mask = torch.ones_like(pred[:, :1], dtype=torch.bool)
    l1 = F.smooth_l1_loss(pred, target, reduction="none", beta=1.0)
    s = ssim(pred, target, window=window, sigma=sigma, reduction="none")
    return _masked_item_mean(l1, mask) + 1.0 - _masked_item_mean(s, mask)


def depth_loss(pred: Tensor, lidar: Tensor, near: float, far: float) -> Tensor:
    """smooth-L1 over pixels with near < LiDAR depth < far; pred, lidar [B, H, W]."""
    mask = (lidar > near) & (lidar < far)
    return _masked_item_mean(F.smooth_l1_loss(pred, lidar, reduction="none", beta=1.0), mask)


def points_in_frustum(points: Tensor, valid: Tensor, camera: Camera, image_size,
                      depth_range) -> Tensor:
    """[B, P] bool: camera-frame points [B, P, 3] (``valid`` [B, P]) whose projection by
    the camera's left view lies in the frustum's pixel extent ``image_size`` (and in the
    image part ``camera.input_shape`` when the camera has it) and whose depth lies in
    ``depth_range``."""
    hom = camera.project(points)
    input_shape = camera.input_shape
    z = points[..., 2]
    with torch.no_grad():
        u = hom[..., 0] / hom[..., 2]
        v = hom[..., 1] / hom[..., 2]
    (hi, wi), (z0, z1) = image_size, depth_range
    ok = valid & (z >= z0) & (z <= z1) & (hom[..., 2] > 0)
    ok &= (u >= 0) & (u <= wi - 1) & (v >= 0) & (v <= hi - 1)
    if input_shape is not None:
        ok &= (u <= input_shape[:, 1, None] - 1) & (v <= input_shape[:, 0, None] - 1)
    return ok & torch.isfinite(u) & torch.isfinite(v)


def sdf_loss(sdf: Tensor, points: Tensor, valid: Tensor, camera: Camera, image_size,
             depth_range, backend: str = "auto") -> Tensor:
    """mean of sdf^2 at the LiDAR points inside the frustum (:func:`points_in_frustum`).
    sdf [B, D, h, w], points [B, P, 3] camera frame, valid [B, P] (the collate's padding
    mask)."""
    ok = points_in_frustum(points, valid, camera, image_size, depth_range)
    s = sample_frustum(sdf[:, None], points.to(sdf.dtype), camera.P2.to(sdf.dtype), image_size,
                       depth_range, backend=backend)[:, 0]
    return _masked_item_mean(s * s, ok)


