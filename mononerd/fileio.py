"""Writing output files so that a failed write names its path and leaves no partial
file that looks complete.

:func:`atomic_write` (and :func:`atomic_write_via`, for writers that take a path) writes
a temporary file beside the target (``.NAME.tmpPID``)
and renames it over the target (``os.replace``): the target is either the old
file or the whole new one. A failed write (disk full, file-size limit, a folder
that is not writable) removes the temporary file and raises :class:`WriteError`
saying which path and why. :func:`output_dir` checks an output-folder argument
(``--out``) before any work is done.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Any, Callable, Optional, Union

__all__ = ["WriteError", "atomic_write", "atomic_write_via", "output_dir", "remove_quietly",
           "write_error"]

_FULL = {errno.ENOSPC, errno.EFBIG, getattr(errno, "EDQUOT", errno.ENOSPC)}
_DENIED = {errno.EACCES, errno.EPERM, errno.EROFS}


class WriteError(OSError):
    """An output file or folder could not be written; the message names the path."""

    def __str__(self) -> str:  # the message alone, without OSError's "[Errno n]" form
        return str(self.args[0]) if self.args else ""


def write_error(path: Union[str, os.PathLike], exc: BaseException,
                what: str = "writing") -> WriteError:  # fmt: skip
    """A :class:`WriteError` for a failed write of ``path``: a full disk or a file-size
    limit (``ENOSPC``, ``EFBIG``, or the failed-write errors of ``torch.save``) is
    named as such."""
    code = getattr(exc, "errno", None)
    text = str(exc)
    if code in _FULL:
        reason = "the disk is full (or a file-size limit was reached)"
    elif isinstance(exc, RuntimeError) and ("unexpected pos" in text or "write failed" in text):
        reason = (f"the write stopped short: the disk is full (or a file-size limit was "
                  f"reached)? ({text})")
    elif code in _DENIED:
        reason = f"not writable ({os.strerror(code)})"
    elif code == errno.ENOTDIR:
        reason = "a part of the path is a file, not a folder"
    else:
        reason = getattr(exc, "strerror", None) or text or type(exc).__name__
    err = WriteError(f"{what} {os.fspath(path)} failed: {reason}")
    err.errno = code
    return err


def remove_quietly(path: Path) -> None:
    """Remove a half-written temporary file, if it is there."""
    try:
        path.unlink()
    except OSError:
        pass


def atomic_write(path: Union[str, os.PathLike], data: Union[bytes, str],
                 fsync: bool = True) -> Path:  # fmt: skip
    """Write ``data`` (str: UTF-8) to ``path`` through a temporary file and a rename;
    ``fsync``: flush it to the disk before the rename. Raises :class:`WriteError`."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
            f.flush()
            if fsync:
                os.fsync(f.fileno())

    return atomic_write_via(path, write)


def atomic_write_via(path: Union[str, os.PathLike], write: Callable[[Path], Any]) -> Path:
    """``write(tmp)`` to a temporary name next to ``path``, then renamed onto it; the
    temporary file is removed when ``write`` fails or is interrupted, and an OSError
    becomes a :class:`WriteError` naming ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException as exc:
        remove_quietly(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise write_error(path, exc) from None
        raise
    return path


def output_dir(path: Union[str, os.PathLike], flag: Optional[str] = "--out") -> Path:
    """Create the output folder ``path`` (and its parents) or raise :class:`WriteError`
    naming ``flag`` when it is a file, lies under a file, or is not writable."""
    path = Path(path)
    name = f"{flag} {path}" if flag else str(path)
    if path.exists() and not path.is_dir():
        raise WriteError(f"{name}: is a file, not a folder")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise WriteError(f"{name}: {parent} is a file, not a folder")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise write_error(path, exc, f"{flag}: creating" if flag else "creating") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise WriteError(f"{name}: the folder is not writable")
    return path
