"""2D image features (paper Sec. 3.1, "image feature extraction"): the dilated ResNet-34
variant of LIGA-Stereo and its SPP + upconv neck, giving F_2D = [B, 32, H/4, W/4].

Layers (the authors' KITTI configuration; parameter counts in ``tests/models``):

- :class:`ResNet`: 7x7 stem at stride 2 (no max-pool), four stages of BasicBlocks
  (ResNet-34: 3, 4, 6, 3 blocks) of widths 64 / 128 / 128 / 128, strides 1, 2, 1, 1,
  dilations 1, 1, 2, 4, BatchNorm. As in the authors' backbone (``block_with_final_relu:
  False``) a block adds its shortcut without a ReLU after the sum; the dilation applies
  to the first 3x3 conv of each block (mmdetection's BasicBlock). Outputs for a
  320 x 1248 input: [64, 160, 624] then three times [128, 80, 312].
- :class:`Neck`: 4 SPP branches (average pool, 1x1 conv to 32 + GroupNorm + ReLU,
  bilinear back to H/4 x W/4) concatenated with the last three stages (512 channels);
  an "upconv" to the input resolution (3x3 conv + BN at H/4 and H/2, each upsampled x2
  and added to a 3x3 conv + BN of the stage-1 map / the image, ReLU); then 3x3 conv
  32 -> 32 + GN + ReLU and a 1x1 conv without bias. The authors keep every 4th pixel of
  that full-resolution map (nearest x0.25). :meth:`Neck.forward` computes the same
  function (tested equal to :meth:`Neck.forward_full_resolution`) but applies the
  GroupNorm, ReLU and 1x1 conv only at the kept pixels, with the GroupNorm statistics
  taken over the full-resolution map as in the definition.

The authors' ``rpnconv`` branch of the neck feeds only the optional 2D auxiliary head and
lives with it (:mod:`mononerd.models.aux2d`); ``ImageBackbone(image, return_context=True)``
also returns its input, the 512-channel concatenation map.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mononerd.models.layers import conv_norm
from mononerd.models.recompute import recomputed

__all__ = ["BasicBlock", "ResNet", "Neck", "ImageBackbone", "load_torchvision_resnet"]


class BasicBlock(nn.Module):
    """out = BN(conv3x3(ReLU(BN(conv3x3_dilated(x))))) + shortcut(x), no final ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, dilation, dilation=dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = (conv_norm(cin, cout, 1, stride) if stride != 1 or cin != cout
                           else None)

    def forward(self, x: Tensor) -> Tensor:
        out = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return out + (x if self.downsample is None else self.downsample(x))


class ResNet(nn.Module):
    """Stem + stages; ``forward`` returns the output of every stage (a list).

    Module names follow torchvision's ResNet (conv1, bn1, layer1..layer4, downsample),
    so a torchvision state dict loads by name where the shapes agree.
    """

    def __init__(self, stem: int = 64, widths: Sequence[int] = (64, 128, 128, 128),
                 blocks: Sequence[int] = (3, 4, 6, 3), strides: Sequence[int] = (1, 2, 1, 1),
                 dilations: Sequence[int] = (1, 1, 2, 4)):
        super().__init__()
        if not len(widths) == len(blocks) == len(strides) == len(dilations):
            raise ValueError("ResNet: widths, blocks, strides and dilations need one entry per "
                             f"stage, got {len(widths)}, {len(blocks)}, {len(strides)}, "
                             f"{len(dilations)}")
        self.conv1 = nn.Conv2d(3, stem, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        cin = stem
        self.stages = []
        for i, (w, n, s, d) in enumerate(zip(widths, blocks, strides, dilations)):
            layer = nn.Sequential(*[BasicBlock(cin if j == 0 else w, w, s if j == 0 else 1, d)
                                    for j in range(n)])
            self.add_module(f"layer{i + 1}", layer)
            self.stages.append(f"layer{i + 1}")
            cin = w
        self.widths = tuple(widths)
        self.recompute = False  # model.recompute "backbone": each stage recomputed

    def forward(self, x: Tensor) -> list[Tensor]:
        x = F.relu(self.bn1(self.conv1(x)))
        outs = []
        for name in self.stages:
            stage = getattr(self, name)
            x = recomputed(stage, x) if self.recompute else stage(x)
            outs.append(x)
        return outs


class Neck(nn.Module):
    """SPP + upconv neck: stage maps -> [B, out_channels, H/4, W/4] (every 4th pixel).

    ``in_widths``: (3, stage-1 width, widths of the last three stages); the last three
    stages share the resolution H/4 x W/4, stage 1 is at H/2.
    """

    def __init__(self, in_widths: Sequence[int] = (3, 64, 128, 128, 128), spp_channels: int = 32,
                 spp_pools: Sequence[Sequence[int]] = ((64, 64), (32, 32), (16, 16), (8, 8)),
                 upconv: Sequence[int] = (64, 32), out_channels: int = 32, gn_groups: int = 32):
        super().__init__()
        img, half, *quarter = in_widths
        self.spp = nn.ModuleList(
            nn.Sequential(nn.AvgPool2d(tuple(p), stride=tuple(p)),
                          nn.Conv2d(quarter[-1], spp_channels, 1, bias=False),
                          nn.GroupNorm(min(gn_groups, spp_channels), spp_channels),
                          nn.ReLU())
            for p in spp_pools)
        concat = spp_channels * len(spp_pools) + sum(quarter)
        self.context_channels = concat
        u0, u1 = upconv
        self.up_conv = nn.ModuleList([conv_norm(concat, u0, 3), conv_norm(u0, u1, 3)])
        self.up_redir = nn.ModuleList([conv_norm(half, u0, 3), conv_norm(img, u1, 3)])
        self.last_conv = nn.Conv2d(u1, out_channels, 3, 1, 1, bias=False)
        self.last_norm = nn.GroupNorm(min(gn_groups, out_channels), out_channels)
        self.last_proj = nn.Conv2d(out_channels, out_channels, 1, bias=False)
        self.stride = 4

    def context(self, stages: list[Tensor]) -> Tensor:
        """The last three stages and the SPP branches concatenated at H/4 x W/4
        [B, 3 x 128 + 4 x 32 = 512, H/4, W/4] (the input of the upconv and of the 2D
        auxiliary head's branch)."""
        shape = stages[-1].shape[-2:]
        spp = [F.interpolate(branch(stages[-1]), shape, mode="bilinear", align_corners=True)
               for branch in self.spp]
        return torch.cat([*stages[-3:], *spp], dim=1)

    def _upconv(self, image: Tensor, stages: list[Tensor], x: Tensor) -> Tensor:
        """The upconv module's full-resolution output [B, upconv[1], H, W] from the
        context map ``x``."""
        for conv, redir, skip in zip(self.up_conv, self.up_redir, (stages[0], image)):
            up = F.interpolate(conv(x), scale_factor=2.0, mode="bilinear", align_corners=False)
            x = F.relu(up + redir(skip))
        return x

    def forward_full_resolution(self, image: Tensor, stages: list[Tensor]) -> Tensor:
        """The authors' definition: the whole neck at the input resolution, then nearest
        x0.25 (rows and columns 0, 4, 8, ...)."""
        x = self._upconv(image, stages, self.context(stages))
        y = self.last_proj(F.relu(self.last_norm(self.last_conv(x))))
        return F.interpolate(y, scale_factor=1.0 / self.stride, mode="nearest")

    def forward(self, image: Tensor, stages: list[Tensor],
                context: Optional[Tensor] = None) -> Tensor:
        """Same function as :meth:`forward_full_resolution`; the GroupNorm normalises the
        kept pixels with statistics over the whole map, so ReLU and the 1x1 conv run on
        1/16 of the pixels. ``context``: :meth:`context` of ``stages`` when the caller
        has it already."""
        if context is None:
            context = self.context(stages)
        y = self.last_conv(self._upconv(image, stages, context))
        s = self.stride
        kept = y[:, :, ::s, ::s]
        gn = self.last_norm
        B, C = y.shape[:2]
        g = y.reshape(B, gn.num_groups, -1)
        var, mean = torch.var_mean(g, dim=2, unbiased=False)
        k = kept.reshape(B, gn.num_groups, -1)
        k = (k - mean[..., None]) * torch.rsqrt(var[..., None] + gn.eps)
        k = k.reshape(kept.shape) * gn.weight[:, None, None] + gn.bias[:, None, None]
        return self.last_proj(F.relu(k))


class ImageBackbone(nn.Module):
    """ResNet + Neck: normalised image [B, 3, H, W] (H, W multiples of 4) ->
    F_2D [B, out_channels, H/4, W/4]; feature pixel (i, j) is image pixel (4i, 4j).
    ``recompute``: keep only the inputs of each ResNet stage and of the neck in the
    forward and recompute the rest in the backward (:mod:`mononerd.models.recompute`;
    per stage rather than per block: the blocks' inputs would stay alive to the peak)."""

    def __init__(self, stem: int = 64, widths: Sequence[int] = (64, 128, 128, 128),
                 blocks: Sequence[int] = (3, 4, 6, 3), strides: Sequence[int] = (1, 2, 1, 1),
                 dilations: Sequence[int] = (1, 1, 2, 4), spp_channels: int = 32,
                 spp_pools: Sequence[Sequence[int]] = ((64, 64), (32, 32), (16, 16), (8, 8)),
                 upconv: Sequence[int] = (64, 32), out_channels: int = 32, gn_groups: int = 32,
                 recompute: bool = False):
        super().__init__()
        if len(widths) < 4:
            raise ValueError("ImageBackbone: the neck needs four stages")
        self.resnet = ResNet(stem, widths, blocks, strides, dilations)
        self.resnet.recompute = recompute
        self.neck = Neck((3, widths[0], *widths[-3:]), spp_channels, spp_pools, upconv,
                         out_channels, gn_groups)
        self.stride = 4
        self.out_channels = out_channels

    def forward(self, image: Tensor, return_context: bool = False):
        """F_2D [B, out_channels, H/4, W/4]; with ``return_context`` the pair
        ``(F_2D, context)``, ``context`` the neck's 512-channel map at H/4 x W/4
        (:meth:`Neck.context`, the 2D auxiliary head's input)."""
        H, W = image.shape[-2:]
        if H % self.stride or W % self.stride:
            raise ValueError(f"ImageBackbone: the image size must be a multiple of "
                             f"{self.stride}, got {H} x {W}")
        stages = self.resnet(image)
        context = self.neck.context(stages)
        if self.resnet.recompute:
            feat = recomputed(self.neck, image, stages, context)
        else:
            feat = self.neck(image, stages, context)
        return (feat, context) if return_context else feat


def load_torchvision_resnet(resnet: ResNet, path: str) -> dict[str, list[str]]:
    """Load the tensors of a torchvision ``resnet34`` state-dict file whose names and
    shapes match ``resnet`` (with the authors' widths: the stem, layer1 and layer2).
    ``path`` "torchvision": torchvision's ImageNet weights, through its weights API
    (:func:`mononerd.models.pretrained.torchvision_resnet34_state`).

    Returns ``{"loaded": [...], "skipped": [...]}`` (names of ``resnet``'s tensors,
    skipped = absent from the file or of another shape). A file that does not hold
    such a state dict raises ValueError naming it.
    """
    from mononerd.models.pretrained import TORCHVISION, torchvision_resnet34_state

    if path == TORCHVISION:
        state = torchvision_resnet34_state()
    else:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise FileNotFoundError(f"model.backbone.pretrained: {path} not found") from None
        except Exception as exc:  # noqa: BLE001 - any unreadable file
            raise ValueError(f"model.backbone.pretrained: {path} is not a torch state-dict "
                             f"file ({type(exc).__name__}: {exc})") from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if (not isinstance(state, dict) or "conv1.weight" not in state
            or not all(isinstance(v, Tensor) for v in state.values())):
        raise ValueError(f"model.backbone.pretrained: {path} is not a torchvision ResNet state "
                         f"dict (expected tensors named conv1.weight, layer1.0.conv1.weight, ...)")
    own = resnet.state_dict()
    loaded = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    for k in [k for k in loaded if k.endswith("num_batches_tracked")]:  # a scalar: goes
        if k.replace("num_batches_tracked", "weight") not in loaded:    # with its norm layer
            del loaded[k]
    resnet.load_state_dict(loaded, strict=False)
    return {"loaded": sorted(loaded), "skipped": sorted(set(own) - set(loaded))}
