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
import random
from typing import Callable, Optional, Union

import numpy as np
import torch

from mononerd.config import Config

__all__ = ["MODEL_KINDS", "ModelFactory", "build_model", "build_teacher", "checkpoint_teacher",
           "count_model_parameters", "resolve_model_factory", "seed_everything",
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
    teacher: Optional[torch.nn.Module] = None,
) -> torch.nn.Module:
    """``factory(cfg)`` (``factory(cfg, teacher=teacher)`` with a teacher) after seeding
    every RNG with ``seed`` (default ``cfg.train.seed``), so the initial weights are a
    function of the seed. Without ``factory``: that of ``cfg.model.kind``."""
    seed_everything(cfg.train.seed if seed is None else seed)
    build = resolve_model_factory(factory or MODEL_KINDS[cfg.model.kind])
    return build(cfg) if teacher is None else build(cfg, teacher=teacher)


def build_teacher(cfg: Config, factory: Union[str, ModelFactory], device=None) -> torch.nn.Module:
    """The LiDAR teacher of feature imitation: ``factory(cfg)`` (``"module:name"`` or a
    callable; it loads its own weights) on ``device``, in eval mode, without gradients.
    See :class:`mononerd.models.MonoNeRD` for what ``teacher(batch)`` must return."""
    teacher = resolve_model_factory(factory)(cfg)
    if not isinstance(teacher, torch.nn.Module):
        raise ValueError(f"the teacher factory {factory!r} returned "
                         f"{type(teacher).__name__}, not a torch.nn.Module")
    return teacher.to(device).eval().requires_grad_(False)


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
