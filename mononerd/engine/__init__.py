"""Training, evaluation, inference and the demo (``mononerd train / eval / infer / demo``).

- :func:`train` (:mod:`~mononerd.engine.trainer`): the training loop, checkpoints,
  resume, logs, DDP under ``torchrun``;
- :func:`evaluate_model`, :func:`evaluate_checkpoint` (:mod:`~mononerd.engine.evaluate`):
  KITTI APs and the rendered-depth error; :func:`load_trained_model`
  (:mod:`~mononerd.engine.model`);
- :func:`infer_frames`, :func:`sample_from_files` (:mod:`~mononerd.engine.infer`)
  and :func:`save_frame_pictures` (:mod:`~mononerd.engine.pictures`);
- :func:`run_demo` (:mod:`~mononerd.engine.demo`);
- :func:`lr_at` (:mod:`~mononerd.engine.schedule`), :func:`save_checkpoint` /
  :func:`load_checkpoint` (:mod:`~mononerd.engine.checkpoint`).

Every function takes ``model_factory`` (``cfg -> nn.Module``, or ``"module:name"``;
default :class:`mononerd.models.MonoNeRD`), so any model following the detector's
contract can be trained and evaluated. Names are imported lazily.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "train": "mononerd.engine.trainer",
    "evaluate_model": "mononerd.engine.evaluate",
    "evaluate_checkpoint": "mononerd.engine.evaluate",
    "load_trained_model": "mononerd.engine.model",
    "infer_frames": "mononerd.engine.infer",
    "sample_from_files": "mononerd.engine.infer",
    "save_frame_pictures": "mononerd.engine.pictures",
    "run_demo": "mononerd.engine.demo",
    "QUICK_OVERRIDES": "mononerd.engine.demo",
    "lr_at": "mononerd.engine.schedule",
    "save_checkpoint": "mononerd.engine.checkpoint",
    "load_checkpoint": "mononerd.engine.checkpoint",
    "CheckpointError": "mononerd.engine.checkpoint",
    "DataError": "mononerd.engine.datasets",
    "prepare_data": "mononerd.engine.datasets",
    "build_model": "mononerd.engine.model",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'mononerd.engine' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
