"""Pieces shared by the model's modules: the conv + norm blocks, the authors'
initialisation, and the reductions over the DDP processes with the normaliser clamp
of the detection losses.

Every block is an ``nn.Sequential`` whose children are numbered as the authors' (conv
``0``, norm ``1``), so parameter names and state-dict keys are those of their
checkpoints.
"""

from __future__ import annotations

import math

import torch.distributed as dist
from torch import Tensor, nn

__all__ = ["NORMALIZER_CLAMP", "conv_norm", "deconv_norm", "init_weights", "norm2d",
           "world_mean", "world_size", "world_sum"]

# CLAMP_VALUE of the authors' heads: classification weights / (num_pos + 10),
# regression, direction and imitation weights / max(num_pos, 10).
NORMALIZER_CLAMP = 10.0


# --------------------------------------------------------------------------- blocks


def norm2d(channels: int, gn: bool, groups: int = 32) -> nn.Module:
    """GroupNorm(``groups``, channels) with ``gn``, else BatchNorm2d(channels)."""
    return nn.GroupNorm(groups, channels) if gn else nn.BatchNorm2d(channels)


def conv_norm(cin: int, cout: int, kernel_size: int = 3, stride: int = 1, dilation: int = 1,
              gn: bool = False, groups: int = 32) -> nn.Sequential:
    """Conv2d (no bias, padding ``dilation (k // 2)``: the size kept at stride 1) + norm
    (:func:`norm2d`): the authors' ``convbn``."""
    pad = dilation * (kernel_size // 2)
    return nn.Sequential(nn.Conv2d(cin, cout, kernel_size, stride, pad, dilation=dilation,
                                   bias=False),
                         norm2d(cout, gn, groups))


def deconv_norm(cin: int, cout: int, gn: bool = False) -> nn.Sequential:
    """ConvTranspose2d(3, stride 2, padding 1, output padding 1; no bias: doubles the
    size) + norm (:func:`norm2d`)."""
    return nn.Sequential(
        nn.ConvTranspose2d(cin, cout, kernel_size=3, stride=2, padding=1, output_padding=1,
                           bias=False),
        norm2d(cout, gn),
    )


def init_weights(module: nn.Module, channels: int) -> None:
    """The authors' initialisation: conv weights N(0, 2 / (k^d out_channels)), norm
    weight 1 / bias 0, linear weights N(0, 2 / C) with zero bias."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Conv3d)):
            n = math.prod(m.kernel_size) * m.out_channels
            nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / n))
        elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d, nn.GroupNorm)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0.0, math.sqrt(2.0) / math.sqrt(channels))
            nn.init.zeros_(m.bias)


# --------------------------------------------------------------------------- DDP


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


def world_size() -> int:
    """The number of processes (1 without torch.distributed)."""
    return dist.get_world_size() if _distributed() else 1


def world_sum(x: Tensor) -> Tensor:
    """``x`` summed over the processes when there are several (every process must call
    it together; a copy, ``x`` is left as it is)."""
    if _distributed() and dist.get_world_size() > 1:
        x = x.clone()
        dist.all_reduce(x)
    return x


def world_mean(x: Tensor) -> Tensor:
    """``x`` averaged over the processes when there are several (every process must call
    it together), detached."""
    if _distributed() and dist.get_world_size() > 1:
        x = x.detach().clone()
        dist.all_reduce(x)
        x = x / dist.get_world_size()
    return x.detach()
