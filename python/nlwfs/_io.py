"""Crash-safe file writes, shared by every writer of the project: the reproduce pipeline and its
report, the dataset store, and the training package's checkpoints, curves and exports.

A reader sees the old file or the new one, never a partial one: the bytes go to a temporary
file beside the target (a dot name, so that globs skip it), are fsynced, then renamed over the
target with ``os.replace``, and the directory is fsynced so that the rename itself survives a
power loss. The temporary file is removed if anything fails.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = [
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_with",
    "fsync_dir",
    "fsync_path",
    "fsync_tree",
    "json_default",
    "replace_synced",
    "temp_path",
]


def fsync_path(p: Path) -> None:
    """fsync the file or directory ``p`` (errors propagate)."""
    fd = os.open(p, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(d: Path) -> None:
    """fsync the directory ``d``, best effort: some filesystems refuse it, and a missing
    directory has nothing to sync."""
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """fsync every file and directory under ``root`` (a file or a directory), then ``root``."""
    if root.is_dir():
        for dirpath, _dirs, files in os.walk(root, topdown=False):
            for name in files:
                fsync_path(Path(dirpath) / name)
            fsync_path(Path(dirpath))
    elif root.exists():
        fsync_path(root)


def temp_path(path: Path, suffix: str = "") -> Path:
    """A fresh temporary name beside ``path``: ``.<name>.tmp-<pid>-<random><suffix>``."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}{suffix}")


def replace_synced(tmp: Path, path: Path, *, mode: int | None = None) -> None:
    """fsync the finished file ``tmp``, give it ``mode`` (if given), rename it to ``path`` and
    fsync the directory."""
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    if mode is not None:
        os.chmod(tmp, mode)
    os.replace(tmp, path)
    fsync_dir(path.parent)


def atomic_write_with(
    path: Path, write: Callable[[Path], None], *, suffix: str = "", mode: int | None = None
) -> None:
    """``write(tmp)`` into a temporary file beside ``path`` (``suffix`` for writers that insist
    on an extension, e.g. ``np.savez``), then :func:`replace_synced`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path, suffix)
    try:
        write(tmp)
        replace_synced(tmp, path, mode=mode)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (module docs)."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(data)

    atomic_write_with(path, write)


def json_default(o: Any) -> Any:
    """``json.dumps`` fallback: numpy scalars and arrays, paths and tuples."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def atomic_write_json(path: Path, obj: Any) -> None:
    """``obj`` as indented JSON (NaN allowed, :func:`json_default` for numpy values), atomically."""
    text = json.dumps(obj, indent=1, sort_keys=False, default=json_default, allow_nan=True)
    atomic_write_bytes(path, (text + "\n").encode())
