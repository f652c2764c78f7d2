"""KITTI-format data: the dataset reader, preprocessing, collate and the synthetic generator.

- :class:`KittiDataset` / :func:`collate_kitti` (``mononerd.data.kitti``, needs torch)
- :func:`make_synthetic` (``mononerd.data.synthetic``, NumPy only)
- file formats and their errors (``mononerd.data.kitti_format``, NumPy only)
- :func:`kitti_lines`: detections -> KITTI label lines (``mononerd.data.kitti_output``,
  NumPy only)

Names are imported lazily, so ``import mononerd.data.kitti_format`` (used by the
evaluator) does not import torch.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "KittiDataset": "mononerd.data.kitti",
    "PreprocessConfig": "mononerd.data.kitti",
    "collate_kitti": "mononerd.data.kitti",
    "DEFAULT_CLASS_MAP": "mononerd.data.kitti",
    "make_synthetic": "mononerd.data.synthetic",
    "KittiFormatError": "mononerd.data.kitti_format",
    "Calibration": "mononerd.data.kitti_format",
    "kitti_lines": "mononerd.data.kitti_output",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'mononerd.data' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
