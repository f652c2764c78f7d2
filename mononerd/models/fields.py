r"""The frustum as a NeRF-like field (paper Sec. 3.2, "Frustum as NeRF", Eqs. 8-10).

- :class:`SDFField` (f1): ``hidden`` x (Conv3d(C, C, 3) + Softplus(beta=100)), then
  Conv3d(C, C + 1, 3): channel 0 is the signed distance s, channels 1..C the features
  V'' (all convs with bias). The Softplus is :class:`LeanSoftplus`: the same function,
  whose backward reads the derivative off its output, so autograd keeps one frustum-sized
  tensor per layer instead of two (the next conv saves that output anyway).
- :class:`RGBField` (f2): Conv3d(C, 3, 3, no bias) + Sigmoid on V'': the colour c.
- :class:`LaplaceBeta`: the learnable scale beta of the Laplace CDF, initialised to
  0.01; the effective value is |beta| + beta_min (1e-4). The density is
  :math:`\sigma = \tfrac{1}{\beta}\Psi_\beta(-s)` (:func:`mononerd.ops.sdf_to_density`).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["LaplaceBeta", "LeanSoftplus", "RGBField", "SDFField"]


class _SoftplusFromOutput(torch.autograd.Function):
    """y = softplus_beta(x) (linear above beta x > threshold, as F.softplus), with
    dy/dx = sigmoid(beta x) = 1 - exp(-beta y) computed from the saved output."""

    @staticmethod
    def forward(ctx, x: Tensor, beta: float, threshold: float) -> Tensor:
        y = torch.nn.functional.softplus(x, beta, threshold)
        ctx.save_for_backward(y)
        ctx.beta = beta
        return y

    @staticmethod
    def backward(ctx, g: Tensor):
        (y,) = ctx.saved_tensors
        return g * -torch.expm1(-ctx.beta * y), None, None


class LeanSoftplus(nn.Module):
    """``nn.Softplus(beta, threshold)`` that saves its output, not its input, for the
    backward (no parameters; the gradient agrees with nn.Softplus to rounding)."""

    def __init__(self, beta: float = 1.0, threshold: float = 20.0):
        super().__init__()
        self.beta, self.threshold = float(beta), float(threshold)

    def forward(self, x: Tensor) -> Tensor:
        return _SoftplusFromOutput.apply(x, self.beta, self.threshold)


class SDFField(nn.Module):
    """F_P [B, C, D, h, w] -> (sdf [B, D, h, w], features V'' [B, C, D, h, w])."""

    def __init__(self, channels: int = 32, hidden: int = 2, softplus_beta: float = 100.0):
        super().__init__()
        layers: list[nn.Module] = []
        for _ in range(hidden):
            layers += [nn.Conv3d(channels, channels, 3, 1, 1), LeanSoftplus(softplus_beta)]
        layers.append(nn.Conv3d(channels, channels + 1, 3, 1, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, frustum: Tensor) -> tuple[Tensor, Tensor]:
        """A channels-last-3d ``frustum`` gives channels-last-3d features (and a
        contiguous sdf); any other, the slices of the last conv's NCDHW output."""
        out = self.net(frustum)
        if out.is_contiguous(memory_format=torch.channels_last_3d) and not out.is_contiguous():
            return (out[:, 0].contiguous(),
                    out[:, 1:].contiguous(memory_format=torch.channels_last_3d))
        return out[:, 0], out[:, 1:]


class RGBField(nn.Module):
    """V'' [B, C, D, h, w] -> colour [B, 3, D, h, w] in (0, 1)."""

    def __init__(self, channels: int = 32):
        super().__init__()
        self.conv = nn.Conv3d(channels, 3, 3, 1, 1, bias=False)

    def forward(self, features: Tensor) -> Tensor:
        return torch.sigmoid(self.conv(features))


class LaplaceBeta(nn.Module):
    """``forward()`` -> the effective beta, a 0-dim tensor |beta| + beta_min."""

    def __init__(self, init: float = 0.01, beta_min: float = 1e-4):
        super().__init__()
        self.beta = nn.Parameter(torch.tensor(float(init)))
        self.beta_min = float(beta_min)

    def forward(self) -> Tensor:
        return self.beta.abs() + self.beta_min
