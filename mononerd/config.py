"""Typed configuration of a MonoNeRD run: dataclasses loaded from YAML.

A config file is a YAML mapping with the sections ``data``, ``model``, ``train``
(and ``name``); every key maps to a field of the dataclasses below, whose defaults
are the paper's KITTI setting. A file may start from another config::

    base: kitti               # a shipped config name, or a path relative to this file
    model:
      frustum: {lifting: cat} # only the keys that change

Mappings are merged key by key into the base; lists and scalars replace it.
:func:`load_config` checks every key and value against the dataclass types: an
unknown or ill-typed key raises :class:`ValueError` naming the key path and the file.

The shipped configs live in the top-level ``configs/`` folder (``kitti``, ``waymo``,
``synthetic`` and ``ablations/*``); ``load_config("kitti")`` finds them by name.
"""

from __future__ import annotations

import dataclasses
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Union

__all__ = [
    "AnchorConfig",
    "BackboneConfig",
    "BEVConfig",
    "Config",
    "DataConfig",
    "FieldsConfig",
    "FrustumConfig",
    "HeadConfig",
    "LidarTeacherConfig",
    "LossConfig",
    "ModelConfig",
    "RenderConfig",
    "SyntheticDataConfig",
    "TrainConfig",
    "VoxelConfig",
    "config_diff",
    "config_dir",
    "config_to_dict",
    "load_config",
    "shipped_configs",
]


# --------------------------------------------------------------------------- data


@dataclass
class SyntheticDataConfig:
    """The embedded synthetic dataset (``mononerd.data.synthetic``), generated into
    ``data.root`` when absent: ``frames`` frames drawn with ``seed``. The other keys are
    options of :class:`mononerd.data.synthetic.SyntheticConfig` of the same name (image
    ``size`` (H, W), ``objects`` per frame, ``pedestrians``, the ``val_fraction`` of the
    frames in ``val.txt``); unset (None) they keep the generator's default."""

    frames: int = 200
    seed: int = 0
    size: Optional[tuple[int, int]] = None
    objects: Optional[tuple[int, int]] = None
    pedestrians: Optional[bool] = None
    val_fraction: Optional[float] = None


@dataclass
class DataConfig:
    """Where the KITTI-format data lives and how images are preprocessed
    (:class:`mononerd.data.PreprocessConfig`)."""

    root: str = "data/kitti"
    classes: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
    train_split: str = "train"
    val_split: str = "val"
    scale: float = 1.0
    crop_height: Optional[int] = 320
    max_width: Optional[int] = 1280
    pad_multiple: int = 32
    load_right: bool = False
    max_truncation: float = 0.98  # training boxes with truncation >= this are dropped
    fov_points: bool = True  # keep only the LiDAR points seen by the camera (the authors')
    cache: bool = False  # keep decoded training samples in memory (small datasets; no workers)
    skip_empty: bool = True  # training re-draws frames without GT of data.classes (the authors')
    synthetic: Optional[SyntheticDataConfig] = None


# --------------------------------------------------------------------------- model


@dataclass
class BackboneConfig:
    """2D backbone (dilated ResNet-34 variant) and neck, paper "Image feature extraction".

    ``widths``/``blocks``/``strides``/``dilations`` per stage; ``stem`` is the width of
    the 7x7 stride-2 stem. The neck concatenates the last three stages with
    ``len(spp_pools)`` SPP branches of ``spp_channels``, upsamples with the
    ``upconv`` widths to the input resolution and ends in ``out_channels``.
    ``pretrained``: path of a torchvision ``resnet34`` state dict, or ``torchvision``
    for torchvision's ImageNet weights (the authors'; :mod:`mononerd.models.pretrained`);
    tensors whose names and shapes match are loaded.
    """

    stem: int = 64
    widths: tuple[int, ...] = (64, 128, 128, 128)
    blocks: tuple[int, ...] = (3, 4, 6, 3)
    strides: tuple[int, ...] = (1, 2, 1, 1)
    dilations: tuple[int, ...] = (1, 1, 2, 4)
    spp_channels: int = 32
    spp_pools: tuple[tuple[int, int], ...] = ((64, 64), (32, 32), (16, 16), (8, 8))
    upconv: tuple[int, int] = (64, 32)
    out_channels: int = 32
    gn_groups: int = 32
    pretrained: Optional[str] = None


@dataclass
class FrustumConfig:
    """Position-aware frustum (paper Eqs. 6-7): D = ``num_planes`` depth bins between
    ``near`` and ``far``; ``lifting`` "qkv" (the paper's) or "cat" (Table 4's
    concatenation); ``jitter``: stratified jitter of the bin boundaries in training."""

    num_planes: int = 72
    near: float = 2.0
    far: float = 59.6
    lifting: str = "qkv"
    jitter: bool = True


@dataclass
class FieldsConfig:
    """f1 (SDF + features) and f2 (RGB) on the frustum, paper "Frustum as NeRF".

    ``enabled=False`` is Table 3 row (a): no 3D conv blocks, no density, the voxel
    features are sampled from F_P directly (and no rendering losses are possible).
    """

    enabled: bool = True
    hidden_convs: int = 2
    softplus_beta: float = 100.0
    beta_init: float = 0.01
    beta_min: float = 1e-4


@dataclass
class RenderConfig:
    """Volume rendering. The own (left) view is always rendered when the fields are on;
    ``other_view``: also render the right camera (paper Fig. 5; needs
    ``data.load_right``), supervised by the right image with weight ``loss.right_rgb``.
    ``background_depth``: the depth of the background (1 - sum of the weights) in the
    rendered depth, ``far`` (``frustum.far``, the authors') or ``last_boundary`` (the
    last plane boundary t_D, jittered in training by up to half a bin below ``far``)."""

    other_view: bool = False
    background_rgb: float = 1.0
    background_depth: str = "far"


@dataclass
class VoxelConfig:
    """Voxel features (paper "Voxel Features Generation"): the grid in the
    pseudo-LiDAR frame, the tanh(density) gate, 3D convs and the height pooling."""

    x: tuple[float, float] = (2.0, 59.6)
    y: tuple[float, float] = (-30.4, 30.4)
    z: tuple[float, float] = (-3.0, 1.0)
    voxel_size: float = 0.2
    density_gate: bool = True
    convs: int = 1
    pool_z: int = 4


@dataclass
class BEVConfig:
    """BEV conv (3x3, height-compressed volume -> ``channels``) + 2D hourglass."""

    channels: int = 64
    gn: bool = True


@dataclass
class AnchorConfig:
    """Anchors of one class: ``size`` (l, w, h) in metres, ``rotations`` (rad),
    ``bottom_height`` (z of the anchor bottom), IoU thresholds for assignment."""

    class_name: str = "Car"
    size: tuple[float, float, float] = (3.9, 1.6, 1.56)
    rotations: tuple[float, ...] = (0.0, 1.57)
    bottom_height: float = -1.78
    matched_threshold: float = 0.6
    unmatched_threshold: float = 0.45


def _kitti_anchors() -> list[AnchorConfig]:
    return [
        AnchorConfig("Car", (3.9, 1.6, 1.56), (0.0, 1.57), -1.78, 0.6, 0.45),
        AnchorConfig("Pedestrian", (0.8, 0.6, 1.73), (0.0, 1.57), -0.6, 0.5, 0.35),
        AnchorConfig("Cyclist", (1.76, 0.6, 1.73), (0.0, 1.57), -0.6, 0.5, 0.35),
    ]


@dataclass
class HeadConfig:
    """Anchor head (LIGA-Stereo ``DetHead``): towers, direction classifier and
    post-processing (score threshold, per-class rotated BEV NMS)."""

    num_convs: int = 2
    gn: bool = True
    anchors: list[AnchorConfig] = field(default_factory=_kitti_anchors)
    dir_offset: float = 0.78539
    dir_limit_offset: float = 0.0
    num_dir_bins: int = 2
    score_threshold: float = 0.1
    nms_threshold: float = 0.25
    nms_pre: int = 4096
    nms_post: int = 500


@dataclass
class Aux2DConfig:
    """The optional 2D auxiliary head of LIGA-Stereo (on when ``loss.aux_2d > 0``): the
    neck's ``rpnconv`` branch (3x3 convs to ``branch`` widths, GN, ReLU) on the 512-channel
    SPP + stage map, an FPN to ``fpn_channels`` with ``num_levels`` outputs (strides 4, 8,
    ...), and an ATSS head (``stacked_convs`` GN towers of ``feat_channels``, one square
    anchor of side ``anchor_scale x stride`` per location, ATSS with ``topk`` candidates per
    level around the projected 3D box centre when ``use_3d_center``); losses: sigmoid focal
    (``loss.focal_alpha`` / ``focal_gamma``) x ``cls_weight``, GIoU x ``bbox_weight``,
    centerness BCE x ``centerness_weight``; post-processing: ``nms_pre`` per level,
    ``score_threshold``, class-wise NMS at ``nms_threshold``, ``max_per_image``.
    ``targets``: the GT 2D boxes, ``projected`` (the 2D boxes of the projected 3D boxes,
    the authors') or ``label`` (the label's 2D boxes)."""

    branch: tuple[int, int] = (128, 32)
    fpn_channels: int = 64
    num_levels: int = 5
    stacked_convs: int = 4
    feat_channels: int = 64
    anchor_scale: float = 16.0
    target_stds: tuple[float, float, float, float] = (0.1, 0.1, 0.2, 0.2)
    topk: int = 9
    use_3d_center: bool = True
    cls_weight: float = 1.0
    bbox_weight: float = 2.0
    centerness_weight: float = 1.0
    score_threshold: float = 0.05
    nms_threshold: float = 0.6
    nms_pre: int = 1000
    max_per_image: int = 100
    targets: str = "projected"


@dataclass
class LossConfig:
    """Loss weights (paper "Loss Function"; detection weights of LIGA-Stereo).
    A weight of 0 switches its term off (it is then not computed)."""

    rgb: float = 1.0
    depth: float = 1.0
    sdf: float = 1.0
    right_rgb: float = 0.0
    cls: float = 1.0
    loc: float = 0.5
    dir: float = 0.2
    iou: float = 1.0
    imitation: float = 0.0
    aux_2d: float = 0.0
    code_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    smooth_l1_beta: float = 1.0 / 9.0
    ssim_window: int = 11
    ssim_sigma: float = 1.5


@dataclass
class LidarTeacherConfig:
    """The built-in LiDAR teacher (``model.kind: lidar_teacher``,
    :class:`mononerd.models.LidarTeacher`): the frame's LiDAR points averaged per voxel of
    the student's grid (``point_features`` 3: x, y, z as LIGA's released teacher; 4 adds
    the reflectance), then dense 3D conv stages (the stage widths ``widths``, each of
    ``blocks`` 3x3x3 conv + BatchNorm3d (``norm_eps``, ``norm_momentum``) + ReLU, the first
    with stride ``z_strides`` along the height; the product of ``z_strides`` must be
    ``voxel.pool_z``) and a 1x1 conv to ``model.channels``: the student's ``volume``."""

    point_features: int = 3
    widths: tuple[int, ...] = (16, 16, 32, 64, 64)
    blocks: tuple[int, ...] = (1, 1, 3, 3, 3)
    z_strides: tuple[int, ...] = (1, 1, 2, 2, 1)
    norm_eps: float = 1e-3
    norm_momentum: float = 0.01


@dataclass
class ModelConfig:
    """The detector. ``channels``: the frustum / voxel feature width (32).
    ``ops_backend``: backend of every fused op (auto | torch | cpp | triton).
    ``channels_last``: run MonoNeRD's 3D stages (the fields' convs, the voxel sampling and
    the voxel convs; they have no BatchNorm) on channels-last-3d tensors (NCDHW
    otherwise; the same math, summed in another order). The LiDAR teacher ignores it:
    its BatchNorm3d loses precision on channels-last-3d input in PyTorch's CPU kernel
    (relative error 8e-5 against 1e-7 for NCDHW, measured on torch 2.13).
    ``recompute``: parts whose activations are recomputed in the backward instead of
    kept (less memory, one more forward of them): any of ``"backbone"``.
    ``kind``: the model the engine builds, ``mononerd`` (:class:`mononerd.models.MonoNeRD`)
    or ``lidar_teacher`` (:class:`mononerd.models.LidarTeacher`, of ``lidar_teacher``)."""

    kind: str = "mononerd"
    channels: int = 32
    ops_backend: str = "auto"
    channels_last: bool = False
    recompute: tuple[str, ...] = ()
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    frustum: FrustumConfig = field(default_factory=FrustumConfig)
    fields: FieldsConfig = field(default_factory=FieldsConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    bev: BEVConfig = field(default_factory=BEVConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    aux_2d: Aux2DConfig = field(default_factory=Aux2DConfig)
    lidar_teacher: LidarTeacherConfig = field(default_factory=LidarTeacherConfig)


# --------------------------------------------------------------------------- training


@dataclass
class TrainConfig:
    """Optimisation (the paper's KITTI schedule): AdamW, a cosine warm-up from
    ``lr / warmup_div`` to ``lr`` over ``warmup_epochs``, then ``lr`` times
    ``lr_decay`` after each epoch in ``decay_epochs``. ``batch_size`` is per process.
    ``grad_clip``: max gradient norm (None: no clipping, as the released runs; on the
    synthetic demo clipping at 10 trained clearly worse, see the README).
    ``sync_bn``: under DDP, BatchNorm statistics over the frames of all processes
    (:mod:`mononerd.models.sync_batchnorm`, the authors' ``--sync_bn``); one process
    trains with plain BatchNorm either way."""

    epochs: int = 60
    batch_size: int = 1
    lr: float = 1e-3
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_epochs: float = 1.0
    warmup_div: float = 10.0
    decay_epochs: tuple[int, ...] = (50,)
    lr_decay: float = 0.1
    lr_clip: float = 1e-7
    grad_clip: Optional[float] = None
    sync_bn: bool = True
    seed: int = 666
    workers: int = 2
    checkpoint_every: int = 1
    keep_checkpoints: int = 10
    eval_every: int = 0
    log_every: int = 1


@dataclass
class Config:
    """A whole run: ``name``, ``data``, ``model``, ``train``."""

    name: str = "mononerd"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    source: Optional[str] = field(default=None, compare=False)  # the file (set by load_config)


# --------------------------------------------------------------------------- loading

RECOMPUTABLE = ("backbone",)  # model.recompute entries
_CHOICES = {
    ("model", "ops_backend"): ("auto", "torch", "cpp", "triton"),
    ("model", "kind"): ("mononerd", "lidar_teacher"),
    ("model", "aux_2d", "targets"): ("projected", "label"),
    ("model", "render", "background_depth"): ("far", "last_boundary"),
    ("model", "frustum", "lifting"): ("qkv", "cat"),
}


def config_dir() -> Path:
    """The shipped ``configs/`` folder (next to the package in a source checkout;
    inside it as ``mononerd/configs`` in a wheel)."""
    here = Path(__file__).resolve().parent
    for cand in (here.parent / "configs", here / "configs"):
        if cand.is_dir():
            return cand
    return here.parent / "configs"


def shipped_configs() -> list[str]:
    """Names accepted by :func:`load_config` (``"kitti"``, ``"ablations/table3_a"``, ...)."""
    root = config_dir()
    return sorted(str(p.relative_to(root).with_suffix("")) for p in root.rglob("*.yaml"))


def _resolve(name_or_path: Union[str, os.PathLike], relative_to: Optional[Path] = None) -> Path:
    p = Path(name_or_path)
    candidates = []
    if relative_to is not None and not p.is_absolute():
        candidates.append(relative_to / p)
    candidates.append(p)
    if p.suffix not in (".yaml", ".yml"):
        candidates.append(config_dir() / f"{p}.yaml")
    for c in candidates:
        if c.is_file():
            return c
    raise FileNotFoundError(
        f"config {str(name_or_path)!r} not found: neither a file nor a shipped config "
        f"(shipped: {', '.join(shipped_configs())})")


def _read_yaml(path: Path) -> dict:
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML ({exc})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a config must be a mapping, got {type(data).__name__}")
    return data


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _load_raw(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    if path.resolve() in seen:
        raise ValueError(f"{path}: circular 'base' chain: {' -> '.join(map(str, seen))}")
    data = _read_yaml(path)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ValueError(f"{path}: 'base' must be a config name or path, got {base!r}")
    base_path = _resolve(base, path.parent)
    return _merge(_load_raw(base_path, seen + (path.resolve(),)), data)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, key: str, file: str) -> Any:
    """``value`` checked against / converted to the annotation ``tp``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)

    def bad(expect: str):
        return ValueError(f"{file}: {key} must be {expect}, got {value!r}")

    if origin is Union:
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(value, inner[0], key, file)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise bad(f"a mapping of {tp.__name__} fields")
        return _build(tp, value, key, file)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise bad(f"a list ({_type_name(tp)})")
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise bad(f"a list of {len(args)} items")
            items = [_convert(v, a, f"{key}[{i}]", file)
                     for i, (v, a) in enumerate(zip(value, args))]
        else:
            a = args[0]
            items = [_convert(v, a, f"{key}[{i}]", file) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if tp is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad("a string")
        return value
    raise TypeError(f"config type {tp!r} of {key} is not supported")  # a bug in this file


def _build(cls: type, data: dict, prefix: str, file: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.name != "source"}
    kwargs = {}
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if k not in names:
            raise ValueError(f"{file}: unknown key {key!r} (known: {', '.join(sorted(names))})")
        kwargs[k] = _convert(v, hints[k], key, file)
        choices = _CHOICES.get(tuple(key.split(".")))
        if choices is not None and kwargs[k] not in choices:
            raise ValueError(f"{file}: {key} must be one of {', '.join(choices)}, got {v!r}")
    return cls(**kwargs)


def _validate(cfg: Config, file: str) -> None:
    m = cfg.model
    if m.frustum.num_planes < 2:
        raise ValueError(f"{file}: model.frustum.num_planes must be >= 2")
    if not 0 < m.frustum.near < m.frustum.far:
        raise ValueError(f"{file}: model.frustum needs 0 < near < far")
    names = [a.class_name for a in m.head.anchors]
    if tuple(names) != tuple(cfg.data.classes):
        raise ValueError(f"{file}: model.head.anchors must list one anchor per class of "
                         f"data.classes {list(cfg.data.classes)} in that order, got {names}")
    if len(m.loss.code_weights) != 7:
        raise ValueError(f"{file}: model.loss.code_weights must have 7 entries")
    if not m.fields.enabled and (m.loss.rgb or m.loss.depth or m.loss.sdf):
        raise ValueError(f"{file}: model.fields.enabled is false (no SDF / RGB fields), so the "
                         f"rendering losses model.loss.rgb/depth/sdf must be 0")
    if m.render.other_view and not cfg.data.load_right:
        raise ValueError(f"{file}: model.render.other_view needs data.load_right: true")
    bad = sorted(set(m.recompute) - set(RECOMPUTABLE))
    if bad:
        raise ValueError(f"{file}: model.recompute may list {', '.join(RECOMPUTABLE)}, "
                         f"got {', '.join(map(repr, bad))}")
    if cfg.train.batch_size < 1:
        raise ValueError(f"{file}: train.batch_size must be >= 1")
    if m.kind == "lidar_teacher":
        _validate_lidar_teacher(m, file)


def _validate_lidar_teacher(m: ModelConfig, file: str) -> None:
    t = m.lidar_teacher
    if not len(t.widths) == len(t.blocks) == len(t.z_strides) >= 1:
        raise ValueError(f"{file}: model.lidar_teacher.widths, blocks and z_strides must have "
                         f"the same length >= 1, got {len(t.widths)}, {len(t.blocks)}, "
                         f"{len(t.z_strides)}")
    if min(t.widths) < 1 or min(t.blocks) < 1 or min(t.z_strides) < 1:
        raise ValueError(f"{file}: model.lidar_teacher.widths, blocks and z_strides must be >= 1")
    prod = 1
    for z in t.z_strides:
        prod *= z
    if prod != m.voxel.pool_z:
        raise ValueError(f"{file}: the product of model.lidar_teacher.z_strides ({prod}) must be "
                         f"model.voxel.pool_z ({m.voxel.pool_z}), so that the teacher's volume "
                         f"has the student's height")
    if t.point_features not in (3, 4):
        raise ValueError(f"{file}: model.lidar_teacher.point_features must be 3 (x, y, z) or 4 "
                         f"(with the reflectance), got {t.point_features}")
    if m.loss.imitation or m.loss.aux_2d:
        raise ValueError(f"{file}: model.kind lidar_teacher has no imitation or 2D head: "
                         f"model.loss.imitation and model.loss.aux_2d must be 0")


def load_config(path: Union[str, os.PathLike, None] = "kitti", **overrides: Any) -> Config:
    """Load a :class:`Config` from a YAML file or a shipped config name.

    ``overrides`` are dotted keys applied last, e.g.
    ``load_config("synthetic", **{"train.epochs": 2})``.
    Raises :class:`ValueError` for an unknown or ill-typed key (naming the key and
    the file) and :class:`FileNotFoundError` for a missing config.
    """
    file = _resolve(path if path is not None else "kitti")
    data = _load_raw(file)
    for dotted, v in overrides.items():
        node = data
        *parents, last = dotted.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = v
    cfg = _build(Config, data, "", str(file))
    cfg.source = str(file)
    _validate(cfg, str(file))
    return cfg


def config_to_dict(cfg: Any) -> Any:
    """A plain (YAML / JSON-able) dict of a config; ``load_config`` of its YAML gives it back."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: config_to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)
                if f.name != "source"}
    if isinstance(cfg, (list, tuple)):
        return [config_to_dict(v) for v in cfg]
    return cfg


def config_diff(a: Any, b: Any, prefix: str = "", only_in_a: bool = True) -> list[str]:
    """The dotted keys (sorted) whose values differ between two :func:`config_to_dict`
    dicts; a key present in one only counts as differing, except a key of ``a`` that
    ``b`` lacks when ``only_in_a`` is False (``b`` predates that option)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b) if only_in_a else set(b)):
            out += config_diff(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k),
                               only_in_a)  # fmt: skip
        return out
    return [] if a == b else [prefix]


def config_from_dict(data: dict, file: str = "<dict>") -> Config:
    """Build a :class:`Config` from :func:`config_to_dict`'s output (checkpoints)."""
    cfg = _build(Config, dict(data), "", file)
    _validate(cfg, file)
    return cfg
