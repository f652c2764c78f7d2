"""Which model a run trains: :class:`mononerd.models.MonoNeRD` unless told otherwise.

The engine takes any ``nn.Module`` built as ``factory(cfg)`` that follows the
detector's contract: ``model(batch)`` on a :func:`mononerd.data.collate_kitti`
batch returns ``{"loss", "losses": {name: 0-dim}}`` in training mode and
``{"detections": [...], "depth", "rgb", "bev_density"}`` in eval mode.
On the command line ``--model MODULE:NAME`` names another factory, and ``mononerd train
--teacher MODULE:NAME`` the factory of a LiDAR teacher for feature imitation
(``--teacher-ckpt RUN/last.pt``: the built-in :class:`mononerd.models.LidarTeacher`
trained with ``mononerd train``, :func:`checkpoint_teacher`). Without a factory the
config's ``model.kind`` picks the model (:data:`MODEL_KINDS`).
"""

from __future__ import annotations

import importlib
import os
import random
from pathlib import Path
from typing import Callable, Optional, Union

import numpy as np
import torch

from mononerd.config import Config, config_from_dict

__all__ = ["MODEL_KINDS", "ModelFactory", "build_model", "build_teacher", "checkpoint_teacher",
           "count_model_parameters", "default_device", "load_pretrained_backbone",
           "load_trained_model", "resolve_device", "resolve_model_factory", "seed_everything",
           "teacher_factory"]

ModelFactory = Callable[[Config], torch.nn.Module]
DEFAULT_MODEL = "mononerd.models:MonoNeRD"
MODEL_KINDS = {"mononerd": DEFAULT_MODEL, "lidar_teacher": "mononerd.models:LidarTeacher"}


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
    teacher: Optional[torch.nn.Module] = None, pretrained: bool = True,
) -> torch.nn.Module:
    """``factory(cfg)`` (``factory(cfg, teacher=teacher)`` with a teacher) after seeding
    every RNG with ``seed`` (default ``cfg.train.seed``), so the initial weights are a
    function of the seed (without ``factory``: that of ``cfg.model.kind``); then the
    pretrained backbone (:func:`load_pretrained_backbone`)
    unless ``pretrained`` is False (a model whose weights come from a checkpoint)."""
    seed_everything(cfg.train.seed if seed is None else seed)
    build = resolve_model_factory(factory or MODEL_KINDS[cfg.model.kind])
    model = build(cfg) if teacher is None else build(cfg, teacher=teacher)
    if pretrained:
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


def default_device() -> str:
    """``"cuda"`` when CUDA is available, else ``"cpu"``."""
    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_device(device: Optional[Union[str, torch.device]] = None,
                   local_rank: int = 0) -> torch.device:  # fmt: skip
    """The device of ``--device`` (None: :func:`default_device`); a bare ``"cuda"`` is
    ``cuda:local_rank``. ``cuda`` without CUDA raises ``ValueError``."""
    device = str(device or default_device())
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError("--device cuda but CUDA is not available (use --device cpu)")
        return torch.device("cuda", local_rank if device == "cuda" else torch.device(device).index)
    return torch.device(device)


def load_trained_model(
    ckpt: Union[str, os.PathLike],
    cfg: Optional[Config] = None,
    device: Union[str, torch.device] = "cpu",
    model_factory=None,
) -> tuple[torch.nn.Module, Config, dict]:
    """(model with the checkpoint's weights on ``device``, config, checkpoint). The
    config is ``cfg`` if given, else the one stored in the checkpoint. A checkpoint
    without a config (when ``cfg`` is None), weights that do not fit the model or hold
    inf/NaN raise :class:`mononerd.engine.checkpoint.CheckpointError`."""
    from mononerd.engine.checkpoint import load_checkpoint, load_weights, require

    device = resolve_device(device)
    state = load_checkpoint(ckpt)
    if cfg is None:
        require(state, ["config"], ckpt, "build its model (or pass the config)")
        cfg = config_from_dict(state["config"], str(ckpt))
    model = build_model(cfg, model_factory, pretrained=False)  # the checkpoint has them
    load_weights(model, state["model"], Path(ckpt))
    return model.to(device), cfg, state


def input_minimum(model: torch.nn.Module) -> Optional[tuple[int, int]]:
    """The smallest network input (H, W) ``model`` accepts, or None when it has no limit
    known here. MonoNeRD's neck average-pools its stride-``s`` (4) features with each
    ``k_h x k_w`` of ``model.backbone.spp_pools``; a pool needs ``ceil(H / s) >= k_h``,
    i.e. ``H >= s (k_h - 1) + 1`` (likewise W)."""
    need = None
    for m in model.modules():
        spp, stride = getattr(m, "spp", None), getattr(m, "stride", None)
        if not isinstance(spp, torch.nn.ModuleList) or not isinstance(stride, int):
            continue
        for branch in spp.modules():
            if isinstance(branch, torch.nn.AvgPool2d):
                kh, kw = torch.nn.modules.utils._pair(branch.kernel_size)
                h, w = stride * (kh - 1) + 1, stride * (kw - 1) + 1
                need = (h, w) if need is None else (max(need[0], h), max(need[1], w))
    return need


def check_input_size(minimum: Optional[tuple[int, int]], batch: dict) -> None:
    """Raise ``ValueError`` naming the frames when ``batch["image"]`` is smaller than
    ``minimum`` (:func:`input_minimum`)."""
    if minimum is None:
        return
    H, W = batch["image"].shape[-2:]
    if H < minimum[0] or W < minimum[1]:
        ids = ", ".join(batch.get("frame_id", [])[:4])
        raise ValueError(
            f"frame {ids}: the network input is {H} x {W} pixels (the image after data.scale, "
            f"crop and padding) but the model needs at least {minimum[0]} x {minimum[1]} "
            f"(model.backbone.spp_pools at stride 4): use larger images or a larger data.scale")


def checkpoint_teacher(path) -> ModelFactory:
    """The factory ``cfg -> LidarTeacher`` of a ``mononerd train`` checkpoint of the
    built-in LiDAR teacher (``model.kind: lidar_teacher``; its config is in the
    checkpoint) with its weights, returning only ``{"bev", "volume"}``
    (``features_only``). The factory checks that the teacher's features have the shapes
    of the student ``cfg``'s (grid, ``pool_z``, ``channels``, ``bev.channels``) and raises
    :class:`ValueError` naming the file otherwise."""
    from mononerd.config import config_from_dict
    from mononerd.engine.checkpoint import load_checkpoint
    from mononerd.models.teacher import LidarTeacher

    def build(cfg: Config) -> torch.nn.Module:
        state = load_checkpoint(path)
        tcfg = config_from_dict(state.get("config", {}), str(path))
        if tcfg.model.kind != "lidar_teacher":
            raise ValueError(f"{path}: not a LiDAR teacher checkpoint (model.kind is "
                             f"{tcfg.model.kind!r}, expected 'lidar_teacher')")
        t, s = tcfg.model, cfg.model
        mine = (t.voxel.x, t.voxel.y, t.voxel.z, t.voxel.voxel_size, t.voxel.pool_z,
                t.channels, t.bev.channels)
        theirs = (s.voxel.x, s.voxel.y, s.voxel.z, s.voxel.voxel_size, s.voxel.pool_z,
                  s.channels, s.bev.channels)
        if mine != theirs:
            raise ValueError(f"{path}: the teacher's features do not fit the student's: "
                             f"(voxel x, y, z, voxel_size, pool_z, channels, bev.channels) "
                             f"are {mine} for the teacher and {theirs} for the student")
        teacher = LidarTeacher(tcfg)
        try:
            teacher.load_state_dict(state["model"])
        except RuntimeError as exc:
            raise ValueError(f"{path}: the weights do not fit its LiDAR teacher: {exc}") from None
        teacher.features_only = True
        return teacher

    return build


def teacher_factory(spec: Optional[str] = None, ckpt=None):
    """The teacher option of ``mononerd train``: ``--teacher MODULE:NAME`` (``spec``) or
    ``--teacher-ckpt PATH`` (``ckpt``, :func:`checkpoint_teacher`), at most one of them;
    None without either."""
    if spec and ckpt:
        raise ValueError("pass either --teacher MODULE:NAME or --teacher-ckpt PATH, not both")
    return checkpoint_teacher(ckpt) if ckpt else spec


def count_model_parameters(model: torch.nn.Module) -> dict[str, int]:
    """Trainable parameters per component and ``total``: a MonoNeRD by the components of
    :func:`mononerd.models.count_parameters`, any other model (the LiDAR teacher) by
    its top-level modules."""
    from mononerd.models import MonoNeRD, count_parameters

    if isinstance(model, MonoNeRD):
        return count_parameters(model)
    counts = {name: sum(p.numel() for p in child.parameters() if p.requires_grad)
              for name, child in model.named_children()}
    counts = {k: v for k, v in counts.items() if v}
    counts["total"] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return counts
