"""Which model a run trains: :class:`mononerd.models.MonoNeRD` unless told otherwise.

The engine takes any ``nn.Module`` built as ``factory(cfg)`` that follows the
detector's contract: ``model(batch)`` on a :func:`mononerd.data.collate_kitti`
batch returns ``{"loss", "losses": {name: 0-dim}}`` in training mode and
``{"detections": [...], "depth", "rgb", "bev_density"}`` in eval mode.
On the command line ``--model MODULE:NAME`` names another factory, and ``mononerd train
--teacher MODULE:NAME`` the factory of a LiDAR teacher for feature imitation.
"""

from __future__ import annotations

import importlib
import random
from typing import Callable, Optional, Union

import numpy as np
import torch

from mononerd.config import Config

__all__ = ["ModelFactory", "build_model", "build_teacher", "load_pretrained_backbone",
           "resolve_model_factory", "seed_everything"]

ModelFactory = Callable[[Config], torch.nn.Module]
DEFAULT_MODEL = "mononerd.models:MonoNeRD"


def resolve_model_factory(spec: Union[str, ModelFactory, None] = None) -> ModelFactory:
    """``None`` -> MonoNeRD; ``"module:name"`` -> that attribute; a callable as is."""
    if callable(spec):
        return spec
    spec = spec or DEFAULT_MODEL
    module_name, sep, attr = spec.partition(":")
    if not sep or not attr:
        raise ValueError(f"model factory must be 'module:name', got {spec!r}")
    try:
        module = importlib.import_module(module_name)
        return getattr(module, attr)
    except (ImportError, AttributeError) as exc:
        raise ImportError(f"cannot load the model {spec!r}: {exc}") from exc


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def build_model(
    cfg: Config, factory: Union[str, ModelFactory, None] = None, seed: Optional[int] = None,
    teacher: Optional[torch.nn.Module] = None,
) -> torch.nn.Module:
    """``factory(cfg)`` (``factory(cfg, teacher=teacher)`` with a teacher) after seeding
    every RNG with ``seed`` (default ``cfg.train.seed``), so the initial weights are a
    function of the seed."""
    seed_everything(cfg.train.seed if seed is None else seed)
    build = resolve_model_factory(factory)
    model = build(cfg) if teacher is None else build(cfg, teacher=teacher)
    load_pretrained_backbone(model, cfg)
    return model


def load_pretrained_backbone(model: torch.nn.Module, cfg: Config) -> Optional[dict]:
    """Load ``cfg.model.backbone.pretrained`` (a torchvision ``resnet34`` state dict) into
    ``model.representation.backbone.resnet`` where the shapes match
    (:func:`mononerd.models.backbone.load_torchvision_resnet`; returns its report, None
    when no file is set). A model without that ResNet raises ValueError."""
    path = cfg.model.backbone.pretrained
    if not path:
        return None
    resnet = getattr(getattr(getattr(model, "representation", None), "backbone", None),
                     "resnet", None)
    if resnet is None:
        raise ValueError(f"model.backbone.pretrained = {path!r}: the model "
                         f"{type(model).__name__} has no representation.backbone.resnet "
                         "to load it into")
    from mononerd.models.backbone import load_torchvision_resnet

    return load_torchvision_resnet(resnet, path)


def build_teacher(cfg: Config, factory: Union[str, ModelFactory], device=None) -> torch.nn.Module:
    """The LiDAR teacher of feature imitation: ``factory(cfg)`` (``"module:name"`` or a
    callable; it loads its own weights) on ``device``, in eval mode, without gradients.
    See :class:`mononerd.models.MonoNeRD` for what ``teacher(batch)`` must return."""
    teacher = resolve_model_factory(factory)(cfg)
    if not isinstance(teacher, torch.nn.Module):
        raise ValueError(f"the teacher factory {factory!r} returned "
                         f"{type(teacher).__name__}, not a torch.nn.Module")
    return teacher.to(device).eval().requires_grad_(False)
