"""Checkpoints: atomic writes, RNG states, rotation.

A checkpoint is a dict saved with :func:`torch.save` holding ``model`` (the state
dict of the bare model), ``optimizer``, ``scheduler``, ``step`` (global steps
done), ``epoch`` (epochs completed), ``rng`` (torch, CUDA, numpy, python and the
data-order generator, per rank) and ``config`` (:func:`mononerd.config.config_to_dict`).
Everything in it is a tensor or a plain Python value, so it loads with
``torch.load(weights_only=True)``.

:func:`save_checkpoint` writes a temporary file in the same folder, fsyncs it and
renames it over the target (``os.replace``): a process killed while saving leaves
the previous file intact, and a failed write (a full disk) raises
:class:`mononerd.fileio.WriteError` naming the file and leaves it unchanged.
:func:`lock_run_dir` gives one process at a time a run folder.
"""

from __future__ import annotations

import math
import os
import random
import shutil
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch

from mononerd.cli import CommandError
from mononerd.fileio import remove_quietly as _remove_quietly
from mononerd.fileio import write_error

__all__ = [
    "CheckpointError",
    "RunLockedError",
    "clean_temporary_files",
    "get_rng_state",
    "load_checkpoint",
    "load_weights",
    "lock_run_dir",
    "non_finite",
    "prune_checkpoints",
    "require",
    "save_checkpoint",
    "set_rng_state",
]


class CheckpointError(ValueError):
    """A checkpoint file is missing or not a mononerd checkpoint."""


class RunLockedError(CommandError):
    """Another process holds the run folder."""


def save_checkpoint(state: dict, path: str | os.PathLike) -> Path:
    """Write ``state`` to ``path`` atomically (temp file + fsync + ``os.replace``); a
    failed write raises :class:`mononerd.fileio.WriteError` and leaves ``path`` as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:  # torch.save reports a failed write as RuntimeError
        _remove_quietly(tmp)
        err = write_error(path, exc, "saving the checkpoint")
        kept = "left as it was" if path.is_file() else "not written"
        raise type(err)(f"{err}; {path.name} is {kept}") from None
    except BaseException:
        _remove_quietly(tmp)
        raise
    _fsync_dir(path.parent)
    return path


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def copy_checkpoint(src: Path, dst: Path) -> None:
    """``dst`` = the content of ``src`` (a hard link when possible), atomically."""
    tmp = dst.with_name(f".{dst.name}.tmp{os.getpid()}")
    try:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    except OSError as exc:
        _remove_quietly(tmp)
        raise write_error(dst, exc, "writing the checkpoint") from None
    except BaseException:
        _remove_quietly(tmp)
        raise


def clean_temporary_files(run_dir: Path) -> list[Path]:
    """Remove the ``.NAME.tmpPID`` files that killed saves left in ``run_dir``; call it
    only while holding the folder (:func:`lock_run_dir`). Returns the removed paths."""
    removed = []
    for p in run_dir.glob(".*.tmp*"):
        if p.is_file():
            _remove_quietly(p)
            removed.append(p)
    return removed


def lock_run_dir(run_dir: Path) -> int:
    """Hold ``run_dir`` for this process: an exclusive ``flock`` on ``run_dir/.lock``
    (the kernel releases it when the process ends, however it ends). Returns the file
    descriptor (close it to release); another holder raises :class:`RunLockedError`."""
    import fcntl

    path = run_dir / ".lock"
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise write_error(path, exc, "creating the lock file") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
        os.close(fd)
        raise _locked(run_dir, holder) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def _locked(run_dir: Path, holder: str) -> RunLockedError:
    who = f" (process {holder})" if holder else ""
    return RunLockedError(f"{run_dir} is in use by another job{who}: wait for it to end or "
                          f"choose another --out")  # fmt: skip


def check_unlocked(run_dir: Path) -> None:
    """Raise :class:`RunLockedError` when a process holds ``run_dir`` (:func:`lock_run_dir`);
    creates nothing."""
    import fcntl

    try:
        fd = os.open(run_dir / ".lock", os.O_RDONLY)
    except OSError:
        return  # no lock file: nobody holds it
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        raise _locked(run_dir, os.pread(fd, 64, 0).decode("ascii", "replace").strip()) from None
    finally:
        os.close(fd)


def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict:
    """Read a checkpoint written by the trainer; a missing, empty, truncated or foreign
    file raises :class:`CheckpointError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: empty file (0 bytes), not a checkpoint")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # truncated zip, pickle of foreign objects, ...
        raise CheckpointError(f"{path}: cannot read the checkpoint "
                              f"({exc or type(exc).__name__})") from None  # fmt: skip
    if not isinstance(state, dict) or "model" not in state:
        raise CheckpointError(f"{path}: not a mononerd checkpoint (no 'model' entry)")
    if not isinstance(state["model"], dict):
        raise CheckpointError(f"{path}: its 'model' entry is not a state dict")
    return state


def require(state: dict, keys: Iterable[str], path: str | os.PathLike, purpose: str) -> None:
    """Raise :class:`CheckpointError` naming ``path`` when ``state`` lacks one of ``keys``
    (``purpose``: what they are needed for, e.g. "resume")."""
    missing = [k for k in keys if k not in state]
    if missing:
        raise CheckpointError(f"{path}: the checkpoint has no {', '.join(map(repr, missing))} "
                              f"entry, needed to {purpose} (not written by mononerd train?)")


def non_finite(tensors: dict[str, Any]) -> list[str]:
    """The names of the floating-point tensors of ``tensors`` (nested dicts and lists
    walked) holding an inf or NaN; one host sync for all of them."""
    names: list[str] = []
    flags: list[torch.Tensor] = []

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, torch.Tensor):
            if v.is_floating_point() and v.numel() and v.device.type != "meta":
                names.append(prefix)
                flags.append(torch.isfinite(v).all())
        elif isinstance(v, dict):
            for k, x in v.items():
                walk(f"{prefix}.{k}" if prefix else str(k), x)
        elif isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                walk(f"{prefix}.{i}", x)
        elif isinstance(v, float) and not math.isfinite(v):
            names.append(prefix)
            flags.append(torch.tensor(False))

    walk("", tensors)
    if not flags:
        return []
    ok = torch.stack([f.cpu() for f in flags]).tolist()
    return [n for n, good in zip(names, ok) if not good]


def load_weights(model: torch.nn.Module, weights: dict, path: str | os.PathLike,
                 check_finite: bool = True) -> None:  # fmt: skip
    """``model.load_state_dict(weights)``; weights that do not fit the model (missing or
    unexpected keys, other shapes) or hold inf/NaN raise :class:`CheckpointError`."""
    own = model.state_dict()
    missing = [k for k in own if k not in weights]
    extra = [k for k in weights if k not in own]
    shapes = [f"{k} {tuple(weights[k].shape)} vs {tuple(v.shape)}" for k, v in own.items()
              if k in weights and isinstance(weights[k], torch.Tensor)
              and weights[k].shape != v.shape]  # fmt: skip

    def few(keys: list[str]) -> str:
        return ", ".join(keys[:4]) + (f", ... ({len(keys)} in all)" if len(keys) > 4 else "")

    problems = []
    if missing:
        problems.append(f"missing {few(missing)}")
    if extra:
        problems.append(f"unexpected {few(extra)}")
    if shapes:
        problems.append(f"other shapes (checkpoint vs model): {few(shapes)}")
    if problems:
        raise CheckpointError(f"{path}: the weights do not fit the model "
                              f"{type(model).__name__} of the config: {'; '.join(problems)}")
    if check_finite:
        bad = non_finite(weights)
        if bad:
            raise CheckpointError(f"{path}: the weights hold inf/NaN values (in {few(bad)}): "
                                  f"the run diverged before this checkpoint; use an earlier one")
    try:
        model.load_state_dict(weights)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: the weights do not fit the model: {exc}") from None


def prune_checkpoints(run_dir: Path, keep: int) -> None:
    """Delete all but the ``keep`` newest ``epoch_N.pt`` (``keep`` <= 0: keep all)."""
    if keep <= 0:
        return
    found = []
    for p in run_dir.glob("epoch_*.pt"):
        try:
            found.append((int(p.stem.split("_", 1)[1]), p))
        except ValueError:
            continue
    for _, p in sorted(found)[:-keep]:
        p.unlink(missing_ok=True)


# ---------------------------------------------------------------------------
# RNG states (as tensors and plain values, loadable with weights_only=True)
# ---------------------------------------------------------------------------
def get_rng_state() -> dict:
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": _py_state_to_plain(random.getstate()),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(
        ("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
         n["cached_gaussian"])
    )  # fmt: skip
    random.setstate(_py_state_from_plain(state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _py_state_to_plain(st: tuple) -> list:
    version, internal, gauss = st
    return [version, list(internal), gauss]


def _py_state_from_plain(st: list) -> tuple:
    version, internal, gauss = st
    return (version, tuple(internal), gauss)
