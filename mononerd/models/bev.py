"""BEV backbone: height compression + the LIGA-Stereo / DSGN hourglass (paper Sec.
"Voxel Features Generation", last step, and LIGA-Stereo Sec. 3.3 "BEV backbone").

The pooled voxel volume ``[B, C, Z, Y, X]`` (pseudo-LiDAR grid: Z up, Y left, X
forward) is flattened along height into a BEV map ``[B, C*Z, Y, X]`` with channel index
``c * Z + z`` (the authors' ``HeightCompression``: a plain ``view``), then

- ``conv``: 3x3 conv ``C*Z -> channels`` (no bias) + GroupNorm(32) (or BatchNorm) + ReLU;
- ``hourglass``: the 2D hourglass of DSGN / LIGA-Stereo (``hourglass2d``), with
  ``c = channels``::

      conv1  3x3 stride 2, c -> 2c, norm, ReLU           1/2
      conv2  3x3,         2c -> 2c, norm   -> pre = ReLU(conv2)
      conv3  3x3 stride 2, 2c -> 2c, norm, ReLU           1/4
      conv4  3x3,         2c -> 2c, norm, ReLU
      conv5  3x3 transposed stride 2, 2c -> 2c, norm   -> post = ReLU(conv5 + pre)   1/2
      conv6  3x3 transposed stride 2, 2c -> c, norm    -> output                     1/1

  Every convolution is bias-free and followed by a norm layer (GroupNorm with 32 groups
  when ``gn``, BatchNorm otherwise). As in the authors' code the output is conv6's
  normalised result: no ReLU and no residual with the input (the ``# +x`` comment in
  their ``hourglass2d`` is not implemented by its ``forward``, and the BEV backbone
  keeps only the first return value).

At the KITTI configuration (in 160 = 32 x 5, channels 64) this has 830,976 parameters,
the authors' ``HgBEVBackbone`` count; the parameter names follow theirs
(``rpn3d_conv2``, ``rpn3d_conv3.conv1`` ... ``conv6``) so their state dict loads.

Odd sizes: the authors' transposed convs use ``output_padding=1``, which doubles the size
(``n -> 2n``) and so only reproduces the input size when Y and X are divisible by 4
(304 x 288 are). Here the transposed convs are called with ``output_size`` set to the size
of the map they are added to / the input, which makes PyTorch pick the output padding
(1 for an even target size, 0 for an odd one): identical to the authors' layers for sizes
divisible by 4, and exact for any other size without padding the map (padding would
change the GroupNorm statistics).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mononerd.models.layers import conv_norm, deconv_norm

__all__ = ["BEVBackbone", "height_compression"]


def height_compression(volume: Tensor) -> Tensor:
    """``[B, C, Z, Y, X] -> [B, C*Z, Y, X]``, channel ``c*Z + z`` (the authors'
    ``HeightCompression``)."""
    if volume.dim() != 5:
        raise ValueError(f"height_compression: expected [B, C, Z, Y, X], got {tuple(volume.shape)}")
    B, C, Z, Y, X = volume.shape
    return volume.reshape(B, C * Z, Y, X)


class Hourglass2d(nn.Module):
    """DSGN / LIGA-Stereo 2D hourglass (see the module docstring); ``[B, c, Y, X]`` in and out."""

    def __init__(self, channels: int, gn: bool = True):
        super().__init__()
        c2 = 2 * channels
        self.conv1 = nn.Sequential(conv_norm(channels, c2, stride=2, gn=gn), nn.ReLU(inplace=True))
        self.conv2 = conv_norm(c2, c2, gn=gn)
        self.conv3 = nn.Sequential(conv_norm(c2, c2, stride=2, gn=gn), nn.ReLU(inplace=True))
        self.conv4 = nn.Sequential(conv_norm(c2, c2, gn=gn), nn.ReLU(inplace=True))
        self.conv5 = deconv_norm(c2, c2, gn)
        self.conv6 = deconv_norm(c2, channels, gn)

    @staticmethod
    def _up(block: nn.Sequential, x: Tensor, size: torch.Size) -> Tensor:
        return block[1](block[0](x, output_size=list(size)))

    def forward(self, x: Tensor) -> Tensor:
        pre = F.relu(self.conv2(self.conv1(x)))
        out = self.conv4(self.conv3(pre))
        post = F.relu(self._up(self.conv5, out, pre.shape[-2:]) + pre)
        return self._up(self.conv6, post, x.shape[-2:])


class BEVBackbone(nn.Module):
    """Height compression + BEV conv + hourglass (LIGA-Stereo ``HgBEVBackbone``).

    Args:
        in_channels: ``C * Z`` of the pooled volume (160 for KITTI: 32 channels x 5 heights).
        channels: BEV width (64).
        gn: GroupNorm(32) if True, BatchNorm2d otherwise.

    ``forward(volume [B, C, Z, Y, X] or an already flat [B, C*Z, Y, X]) -> [B, channels, Y, X]``
    for any Y, X >= 1.
    """

    def __init__(self, in_channels: int, channels: int = 64, gn: bool = True):
        super().__init__()
        self.in_channels = in_channels
        self.channels = channels
        self.rpn3d_conv2 = nn.Sequential(conv_norm(in_channels, channels, gn=gn),
                                         nn.ReLU(inplace=True))
        self.rpn3d_conv3 = Hourglass2d(channels, gn)

    def forward(self, volume: Tensor) -> Tensor:
        x = height_compression(volume) if volume.dim() == 5 else volume
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(
                f"BEVBackbone: expected [B, C, Z, Y, X] with C*Z = {self.in_channels} (or "
                f"[B, {self.in_channels}, Y, X]), got {tuple(volume.shape)}")
        return self.rpn3d_conv3(self.rpn3d_conv2(x))
