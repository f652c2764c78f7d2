"""ImageNet initialisation of the backbone from torchvision (``model.backbone.pretrained:
torchvision``).

The authors start the ResNet-34's stem, layer1 and layer2 from torchvision's ImageNet
``resnet34`` (``ResNet34_Weights.IMAGENET1K_V1``, loaded non-strictly after their own
initialisation, so layer3 / layer4 of other widths stay random).
:func:`torchvision_resnet34_state` fetches that state dict through torchvision's weights
API (``get_state_dict``: ``torch.hub.load_state_dict_from_url`` with its hash check,
cached under ``torch.hub.get_dir()/checkpoints``);
:func:`mononerd.models.backbone.load_torchvision_resnet` then loads the tensors whose
names and shapes match. A missing torchvision or a failed download raises
:class:`PretrainedWeightsError` saying what to do instead (a local file path).
:func:`pretrained_warning` is the message ``mononerd train`` prints when a config with
the authors' backbone starts without pretrained weights.
"""

from __future__ import annotations

from typing import Optional

from torch import Tensor

from mononerd.config import Config

__all__ = ["TORCHVISION", "PretrainedWeightsError", "pretrained_warning",
           "torchvision_resnet34_state"]

TORCHVISION = "torchvision"  # the value of model.backbone.pretrained that selects them


class PretrainedWeightsError(RuntimeError):
    """torchvision's ImageNet weights cannot be had (no torchvision, offline, bad file)."""


def _download(progress: bool = True) -> dict[str, Tensor]:
    """The state dict of torchvision's ``ResNet34_Weights.IMAGENET1K_V1`` (downloaded
    once, then read from torch hub's cache)."""
    try:
        from torchvision.models import ResNet34_Weights
    except ImportError as exc:
        raise PretrainedWeightsError(
            f"model.backbone.pretrained: torchvision needs the torchvision package ({exc}); "
            f"install it (pip install torchvision) or set model.backbone.pretrained to the "
            f"path of a torchvision resnet34 state-dict file") from None
    weights = ResNet34_Weights.IMAGENET1K_V1
    try:
        return weights.get_state_dict(progress=progress, check_hash=True)
    except (OSError, RuntimeError, ValueError) as exc:  # URLError is an OSError; bad hash
        raise PretrainedWeightsError(
            f"model.backbone.pretrained: torchvision: cannot download torchvision's ImageNet "
            f"resnet34 weights from {weights.url} ({type(exc).__name__}: {exc}); on a machine "
            f"without internet download that file elsewhere and set "
            f"model.backbone.pretrained to its path") from None


def torchvision_resnet34_state(progress: bool = True) -> dict[str, Tensor]:
    """torchvision's ImageNet ``resnet34`` state dict (names ``conv1.weight``,
    ``bn1.*``, ``layer1.0.conv1.weight``, ..., ``fc.*``)."""
    state = _download(progress)
    if not isinstance(state, dict) or "conv1.weight" not in state:
        raise PretrainedWeightsError("model.backbone.pretrained: torchvision: the downloaded "
                                     "file is not a ResNet state dict (no conv1.weight)")
    return state


def pretrained_warning(cfg: Config) -> Optional[str]:
    """A warning when ``cfg`` has the authors' backbone (a ``mononerd`` model whose stem,
    layer1 and layer2 have torchvision resnet34's shapes: stem 64, widths 64 and 128, 3
    and 4 blocks) and ``model.backbone.pretrained`` is null; None otherwise."""
    m = cfg.model
    b = m.backbone
    authors = (m.kind == "mononerd" and b.stem == 64 and tuple(b.widths[:2]) == (64, 128)
               and tuple(b.blocks[:2]) == (3, 4))  # fmt: skip
    if not authors or b.pretrained:
        return None
    return ("model.backbone.pretrained is null: the ResNet-34 backbone starts from random "
            "weights. The authors start its stem, layer1 and layer2 from torchvision's "
            "ImageNet resnet34 (IMAGENET1K_V1; layer3 and layer4 are random); set "
            "model.backbone.pretrained: torchvision (needs torchvision and internet once) or "
            "the path of a resnet34 state-dict file.")
