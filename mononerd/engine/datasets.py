"""The datasets of a run: checks before training, the synthetic set, the training
dataset's views (truncated boxes dropped, a cache), the seeded data order, moving a
batch to the device. The folder layout is :mod:`mononerd.data.kitti`'s.

:func:`prepare_data` makes sure ``cfg.data.root`` holds what the run needs
(generating the embedded synthetic dataset when ``cfg.data.synthetic`` is set and
the folder lacks it) and raises :class:`DataError` naming the folder, split file
or class that does not fit, before any training starts.

The data order is a seeded permutation per epoch (``torch.randperm`` with a
generator seeded by ``seed + epoch``), padded and split across the ranks as
:class:`torch.utils.data.DistributedSampler` does; so a resumed run at step k of
an epoch skips its first k batches without loading them.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Optional, Sequence

import torch

from mononerd.config import Config

__all__ = [
    "DataError",
    "build_dataset",
    "epoch_batches",
    "order_generator",
    "prepare_data",
    "preprocess_config",
    "to_device",
]


class DataError(ValueError):
    """The data folder, a split or the classes do not fit the config."""


def preprocess_config(cfg: Config):
    """The :class:`mononerd.data.PreprocessConfig` of a run: every preprocessing option
    ``cfg.data`` has (same name), and the depth map's range from ``model.frustum``."""
    import dataclasses

    from mononerd.data.kitti import PreprocessConfig

    names = {f.name for f in dataclasses.fields(PreprocessConfig)}
    opts = {k: v for k, v in dataclasses.asdict(cfg.data).items() if k in names}
    return PreprocessConfig(**opts, depth_range=(cfg.model.frustum.near, cfg.model.frustum.far))


def ensure_data(cfg: Config, progress: bool = True) -> Path:
    """Generate the synthetic dataset into ``cfg.data.root`` when ``cfg.data.synthetic``
    is set and the folder holds no dataset (or one we generated with other options)."""
    root = Path(cfg.data.root)
    syn = cfg.data.synthetic
    if syn is None:
        return root
    if not (root / "SYNTHETIC").is_file() and _complete(root, cfg.data.train_split):
        return root  # a dataset that is not ours: used as it is
    import dataclasses

    from mononerd.data.synthetic import ensure_synthetic

    marker = root / "SYNTHETIC"
    before = marker.read_text() if marker.is_file() else None
    # the options set in the config; the generator's defaults for the rest
    opts = {k: tuple(v) if isinstance(v, list) else v
            for k, v in dataclasses.asdict(syn).items() if v is not None}
    ensure_synthetic(root, progress=progress, **opts)
    if progress and marker.read_text() != before:
        print(f"generated the synthetic dataset ({syn.frames} frames) in {root}", flush=True)
    return root


def _complete(root: Path, split: str) -> bool:
    """The split file exists and every frame of it has its image (a generation killed
    half-way leaves the split files but not all the frames, and no marker)."""
    from mononerd.data.kitti import frame_dir, frame_file, split_file
    from mononerd.data.kitti_format import KittiFormatError, read_split_file

    f = split_file(root, split)
    if not f.is_file():
        return False
    try:
        ids = [fid for fid, _ in read_split_file(f)]
    except KittiFormatError:
        return True  # malformed: reported by the checks
    images = frame_dir(root, split, "image_2")
    have = {p.name for p in images.iterdir()} if images.is_dir() else set()
    return bool(ids) and all(frame_file(root, split, "image_2", fid).name in have for fid in ids)


def prepare_data(
    cfg: Config, splits: Sequence[str], progress: bool = True, generate: bool = True
) -> Path:
    """Check (and for a synthetic config generate) the data of ``splits``.

    Raises :class:`DataError` naming the folder / split file / classes when the data
    does not fit the config; the per-frame files are checked by :class:`KittiDataset`
    (:class:`KittiFormatError` naming the split file, line and missing file).
    """
    from mononerd.data.kitti import image_sets_dir, split_dir, split_file
    from mononerd.data.kitti_format import read_split_file

    root = Path(cfg.data.root)
    if generate:
        ensure_data(cfg, progress)
    if not root.is_dir():
        raise DataError(
            f"data folder {root} not found (set data.root in the config or pass --data DIR)"
        )
    sets = image_sets_dir(root)
    have = sorted(p.stem for p in sets.glob("*.txt")) if sets.is_dir() else []
    for split in splits:
        f = split_file(root, split)
        if not f.is_file():
            raise DataError(
                f"{root}: split {split!r} not found: no {f} (splits there: "
                f"{', '.join(have) if have else 'none; is this a KITTI-format folder?'})"
            )
        if not read_split_file(f):
            raise DataError(f"{f}: the split file of {split!r} is empty (no frame ids)")
    for split in splits:
        base = split_dir(root, split)
        if not base.is_dir():
            raise DataError(f"{root}: no {base.name}/ folder for split {split!r} (is this a "
                            "KITTI-format folder?)")
    _check_classes(cfg, root, splits)
    return root


def _check_classes(cfg: Config, root: Path, splits: Sequence[str]) -> None:
    from mononerd.data.kitti import DEFAULT_CLASS_MAP, frame_dir, frame_file, split_file
    from mononerd.data.kitti_format import KITTI_TYPES, read_split_file
    from mononerd.eval.kitti import MIN_OVERLAPS

    unknown = [c for c in cfg.data.classes if c not in MIN_OVERLAPS]
    if unknown:
        raise DataError(
            f"{cfg.source or 'config'}: data.classes {unknown} unknown to the KITTI evaluator "
            f"(known: {', '.join(MIN_OVERLAPS)})"
        )
    split = cfg.data.train_split if cfg.data.train_split in splits else splits[0]
    label_dir = frame_dir(root, split, "label_2")
    if not label_dir.is_dir():
        return
    names: dict[str, int] = {}
    foreign: dict[str, str] = {}  # a class name that is not KITTI's -> its first file:line
    for fid, _ in read_split_file(split_file(root, split)):
        path = frame_file(root, split, "label_2", fid)
        try:
            with open(path, encoding="utf-8") as f:
                for number, line in enumerate(f, start=1):
                    tok = line.split(maxsplit=1)
                    if tok:
                        n = DEFAULT_CLASS_MAP.get(tok[0], tok[0])
                        names[n] = names.get(n, 0) + 1
                        if tok[0] not in KITTI_TYPES and tok[0] not in foreign:
                            foreign[tok[0]] = f"{path}:{number}"
        except (OSError, UnicodeDecodeError):
            return  # KittiDataset names missing / unreadable files
    for name, where in foreign.items():
        print(f"warning: {where}: class {name!r} is not a KITTI class ({', '.join(KITTI_TYPES)})"
              f"; its objects count as none of data.classes", file=sys.stderr)  # fmt: skip
    if not any(names.get(c, 0) for c in cfg.data.classes):
        found = ", ".join(f"{k} ({v})" for k, v in sorted(names.items())) or "no objects"
        raise DataError(
            f"{label_dir}: none of data.classes {list(cfg.data.classes)} occurs in the "
            f"labels of split {split!r} (found: {found})"
        )


def build_dataset(
    cfg: Config,
    split: str,
    training: bool = False,
    ids: Optional[Sequence[str]] = None,
    load_points: Optional[bool] = None,
):
    """The :class:`KittiDataset` of ``split`` with the config's preprocessing. For
    training, boxes with truncation >= ``cfg.data.max_truncation`` are dropped, then with
    ``cfg.data.skip_empty`` frames left without GT are re-drawn
    (:class:`mononerd.engine.empty_frames.RedrawEmpty`)."""
    from mononerd.data.kitti import KittiDataset, frame_dir

    root = Path(cfg.data.root)
    if load_points is None:
        load_points = frame_dir(root, split, "velodyne").is_dir()
    ds = KittiDataset(
        root,
        split=split,
        classes=cfg.data.classes,
        preprocess=preprocess_config(cfg),
        load_right=cfg.data.load_right,
        load_points=load_points,
        ids=ids,
    )
    if training:
        ds = _DropTruncated(ds, cfg.data.max_truncation)
        if cfg.data.cache:
            ds = _Cached(ds)
        if cfg.data.skip_empty:
            from mononerd.engine.empty_frames import RedrawEmpty

            ds = RedrawEmpty(ds, cfg.train.seed, f"split {split!r} of {root}")
    return ds


class _Cached(torch.utils.data.Dataset):
    """Each sample decoded once and kept in memory (``data.cache``; the trainer then
    loads in the main process, so the cache lives as long as the run)."""

    def __init__(self, ds):
        self.ds, self.samples = ds, {}

    def __len__(self) -> int:
        return len(self.ds)

    def __getattr__(self, name):
        if name in ("ds", "samples"):
            raise AttributeError(name)
        return getattr(self.ds, name)

    def __getitem__(self, i: int) -> dict[str, Any]:
        if i not in self.samples:
            self.samples[i] = self.ds[i]
        return dict(self.samples[i])


class _DropTruncated(torch.utils.data.Dataset):
    """Training view of a dataset: objects with truncation >= ``max_t`` removed."""

    _KEYS = ("gt_boxes_cam", "gt_boxes_lidar", "gt_classes", "gt_boxes_2d", "gt_truncated",
             "gt_occluded", "gt_alpha", "gt_difficulty")  # fmt: skip

    def __init__(self, ds, max_t: float):
        self.ds, self.max_t = ds, max_t

    def __len__(self) -> int:
        return len(self.ds)

    def __getattr__(self, name):  # frame_ids, classes, ...
        if name == "ds":
            raise AttributeError(name)
        return getattr(self.ds, name)

    def __getitem__(self, i: int) -> dict[str, Any]:
        s = self.ds[i]
        keep = s["gt_truncated"] < self.max_t
        if bool(keep.all()):
            return s
        for k in self._KEYS:
            s[k] = s[k][keep]
        s["gt_names"] = [n for n, k in zip(s["gt_names"], keep.tolist()) if k]
        return s


# ---------------------------------------------------------------------------
# data order
# ---------------------------------------------------------------------------
def order_generator(seed: int, epoch: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed) + int(epoch))


def epoch_batches(
    n: int,
    batch_size: int,
    generator: torch.Generator,
    rank: int = 0,
    world_size: int = 1,
) -> list[list[int]]:
    """This rank's batches of one epoch: a permutation of ``range(n)`` drawn from
    ``generator``, padded by repetition to a multiple of ``world_size``, every
    ``world_size``-th index from ``rank`` (DistributedSampler), in batches of
    ``batch_size`` (the last one may be smaller). Rank r's k-th batch and the
    other ranks' k-th batches together are the k-th batch of one process with a
    batch of ``world_size * batch_size``."""
    perm = torch.randperm(n, generator=generator).tolist()
    total = -(-n // world_size) * world_size
    while len(perm) < total:
        perm += perm[: total - len(perm)]
    mine = perm[rank::world_size]
    return [mine[i : i + batch_size] for i in range(0, len(mine), batch_size)]


def to_device(batch: dict[str, Any], device: torch.device | str) -> dict[str, Any]:
    """Every tensor value of a batch, and its ``camera``, moved to ``device`` (lists
    stay)."""
    from mononerd.geometry import Camera

    non_blocking = str(device).startswith("cuda")
    return {
        k: v.to(device, non_blocking=non_blocking)
        if isinstance(v, (torch.Tensor, Camera)) else v
        for k, v in batch.items()
    }


def seed_worker(worker_id: int) -> None:
    """DataLoader worker seeding from the loader's base seed (numpy, python)."""
    import random

    import numpy as np

    s = torch.initial_seed() % 2**32
    np.random.seed(s)
    random.seed(s)
    del worker_id

