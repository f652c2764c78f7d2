r"""Position-aware frustum (paper Sec. 3.2, Eqs. 6-7): lift F_2D [B, C, h, w] to a
frustum F_P [B, C, D, h, w] over D depth planes.

Depth planes (:func:`plane_layout`, the one place that turns ``num_planes``, ``near``
and ``far`` into planes): the boundaries are ``linspace(0, 1, D + 1)`` in normalised
depth, ``t = near + (far - near) linspace(0, 1, D + 1)`` in metres. In training each
boundary is jittered inside its bin (stratified sampling: uniformly between the
neighbouring bin midpoints, one draw per batch item shared by all pixels); evaluation
uses the plain boundaries. Plane k sits at its lower boundary t_k and spans
t_{k+1} - t_k; its normalised depth is ``s_k = (t_k - near) / (far - near)``.

Frustum pixel (i, j) is input pixel (stride i, stride j), so the fused sampling ops'
``image_size`` (the align-corners pixel extent) is ``(stride (h - 1) + 1, stride (w - 1)
+ 1)`` (:func:`pixel_extent`) and their ``depth_range`` is the un-jittered
``(t_0, t_{D-1}) = (near, near + (far - near) (D - 1) / D)``.

QKV lifting, as the authors code it: the query of frustum sample (u, v, s) is
:math:`Q = W_q [u', v', s] + b_q` (u' = u/w 2 - 1, v' = v/h 2 - 1 at feature
resolution), key and value are linear maps of the pixel's feature,
:math:`K = W_k f + b_k`, :math:`V = W_v f + b_v`, and per channel c (an element-wise
product, no sum over channels, one head)

.. math::  F_P[c, d] = \mathrm{softmax}_d(Q[d, c]\,K[c])\;V[c].

Since K and V do not depend on d and Q is affine in (u', v', s), the u', v' and bias
terms of Q K are constant along d and cancel in the softmax:
:math:`F_P[c, d] = \mathrm{softmax}_d(K[c]\,W_q[c, 2]\,s_d)\,V[c]`.
:meth:`PositionAwareFrustum.forward` computes this form (no [B, h, w, D, C] query
tensor) and, when gradients are needed, keeps only K W_q[:, 2], V and s for the
backward, which recomputes the softmax (two frustum-sized tensors fewer held between
forward and backward); :func:`qkv_frustum_reference` is the literal formulation
(tested equal, forward and gradients).

"Cat." lifting (Table 4): a learned positional embedding MLP(u', v', s) (Linear 3 -> C,
ReLU, Linear C -> C) concatenated with the feature repeated along D, fused by a
Conv3d(2C, C, 3). (The authors' code builds that conv into a tuple by a stray comma,
so the variant cannot run there.)
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

__all__ = ["PlaneLayout", "PositionAwareFrustum", "normalised_pixel_grid", "pixel_extent",
           "plane_boundaries", "plane_layout", "qkv_frustum_reference"]


def _lift(k: Tensor, v: Tensor, s: Tensor) -> Tensor:
    """softmax_d(k[c] s_d) v[c]: k, v [B, C, h, w], s [B, D] -> [B, C, D, h, w]."""
    logits = k[:, :, None] * s[:, None, :, None, None]
    return logits.softmax(dim=2) * v[:, :, None]


def plane_boundaries(batch: int, num_planes: int, jitter: bool,
                     generator: Optional[torch.Generator] = None,
                     device: Optional[torch.device] = None) -> Tensor:
    """Normalised boundaries s [B, D + 1] in [0, 1]; with ``jitter`` each boundary is
    drawn uniformly between the midpoints of its neighbouring bins (the first in
    [0, mid_0], the last in [mid_{D-1}, 1]), independently per batch item."""
    s = torch.linspace(0.0, 1.0, num_planes + 1, device=device)
    s = s.expand(batch, num_planes + 1)
    if not jitter:
        return s.contiguous()
    mids = 0.5 * (s[:, 1:] + s[:, :-1])
    lower = torch.cat([s[:, :1], mids], dim=1)
    upper = torch.cat([mids, s[:, -1:]], dim=1)
    u = torch.rand(batch, num_planes + 1, generator=generator, device="cpu").to(s.device)
    return lower + (upper - lower) * u


class PlaneLayout(NamedTuple):
    """The depth planes of a batch (:func:`plane_layout`).

    ``boundaries`` t [B, D + 1] in metres; ``positions`` s [B, D], the normalised depth
    ``(t_k - near) / (far - near)`` of each plane's lower boundary (the frustum's
    position input); ``depth_range`` ``(t_0, t_{D-1})`` of the un-jittered planes (the
    fused sampling ops' argument)."""

    boundaries: Tensor
    positions: Tensor
    depth_range: tuple[float, float]


def plane_layout(batch: int, num_planes: int, near: float, far: float, jitter: bool,
                 generator: Optional[torch.Generator] = None,
                 device: Optional[torch.device] = None) -> PlaneLayout:
    """The planes of ``num_planes`` bins over [near, far] metres (jittered with
    ``jitter``, :func:`plane_boundaries`). ``positions`` are computed from the metric
    boundaries, so they are the normalised depths of the float32 planes that are
    rendered (up to one float32 ulp from the normalised draw)."""
    t = near + (far - near) * plane_boundaries(batch, num_planes, jitter, generator, device)
    s = (t[:, :-1] - near) / (far - near)
    last = near + (far - near) * (num_planes - 1) / num_planes
    return PlaneLayout(t, s, (float(near), float(last)))


def pixel_extent(h: int, w: int, stride: int) -> tuple[float, float]:
    """The fused sampling ops' ``image_size`` of a frustum of [h, w] pixels whose pixel
    (i, j) is input pixel (stride i, stride j): the align-corners extent
    ``(stride (h - 1) + 1, stride (w - 1) + 1)`` (not the input's size)."""
    return float(stride * (h - 1) + 1), float(stride * (w - 1) + 1)


def normalised_pixel_grid(h: int, w: int, device=None, dtype=torch.float32) -> Tensor:
    """(u/w 2 - 1, v/h 2 - 1) of every feature pixel, [h, w, 2] (the authors' query input)."""
    v, u = torch.meshgrid(torch.arange(h, device=device, dtype=dtype),
                          torch.arange(w, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u / w, v / h], dim=-1) * 2 - 1


def qkv_frustum_reference(feat: Tensor, s: Tensor, to_q: nn.Linear, to_k: nn.Linear,
                          to_v: nn.Linear) -> Tensor:
    """The literal QKV lifting: Q [B, h, w, D, C] from (u', v', s), softmax over D.
    feat [B, C, h, w], s [B, D] (plane positions) -> [B, C, D, h, w]."""
    B, C, h, w = feat.shape
    D = s.shape[1]
    uv = normalised_pixel_grid(h, w, feat.device, feat.dtype)
    coords = torch.cat([uv[None, :, :, None, :].expand(B, h, w, D, 2),
                        s[:, None, None, :, None].expand(B, h, w, D, 1)], dim=-1)
    q = to_q(coords)                                   # [B, h, w, D, C]
    f = feat.permute(0, 2, 3, 1)[:, :, :, None, :]     # [B, h, w, 1, C]
    att = (q * to_k(f)).softmax(dim=3)
    return (att * to_v(f)).permute(0, 4, 3, 1, 2)


class PositionAwareFrustum(nn.Module):
    """F_2D [B, C, h, w] and plane positions s [B, D] -> F_P [B, C, D, h, w]."""

    def __init__(self, channels: int = 32, lifting: str = "qkv"):
        super().__init__()
        if lifting not in ("qkv", "cat"):
            raise ValueError(f"PositionAwareFrustum: lifting must be 'qkv' or 'cat', got "
                             f"{lifting!r}")
        self.lifting = lifting
        C = channels
        if lifting == "qkv":
            self.to_q = nn.Linear(3, C)
            self.to_k = nn.Linear(C, C)
            self.to_v = nn.Linear(C, C)
        else:
            self.position = nn.Sequential(nn.Linear(3, C), nn.ReLU(), nn.Linear(C, C))
            self.fusion = nn.Conv3d(2 * C, C, 3, 1, 1)

    def forward(self, feat: Tensor, s: Tensor) -> Tensor:
        if self.lifting == "cat":
            return self._cat(feat, s)
        x = feat.permute(0, 2, 3, 1)                                  # [B, h, w, C]
        k = (self.to_k(x) * self.to_q.weight[:, 2]).permute(0, 3, 1, 2)  # K_c Wq[c, 2]
        v = self.to_v(x).permute(0, 3, 1, 2)
        s = s.to(k.dtype)
        if torch.is_grad_enabled() and (k.requires_grad or v.requires_grad):
            # autograd keeps only k, v, s; the lifting is recomputed in the backward
            return checkpoint(_lift, k, v, s, use_reentrant=False)
        return _lift(k, v, s)

    def _cat(self, feat: Tensor, s: Tensor) -> Tensor:
        B, C, h, w = feat.shape
        D = s.shape[1]
        uv = normalised_pixel_grid(h, w, feat.device, feat.dtype)
        coords = torch.cat([uv[None, None].expand(B, D, h, w, 2),
                            s[:, :, None, None, None].to(feat.dtype).expand(B, D, h, w, 1)],
                           dim=-1)
        pos = self.position(coords).permute(0, 4, 1, 2, 3)           # [B, C, D, h, w]
        return self.fusion(torch.cat([pos, feat[:, :, None].expand(B, C, D, h, w)], dim=1))
