"""Atomic, durable writes: write to a temporary file (or folder) beside the target, flush it to
disk, rename it over the target and flush the folder that holds it, so a crash, a kill or a power
cut leaves the old artefact or the complete new one, and a rename that returned is on disk before
Dagster records the materialisation.

A folder is replaced by exchanging it with the new one in one ``renameat2(RENAME_EXCHANGE)``
(Linux 3.15+, on ext4, XFS, Btrfs, tmpfs and most local file systems), so a reader never finds the
folder missing; where the file system cannot exchange, the old folder is moved aside first and the
new one renamed into place, which leaves a moment without it.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

import numpy as np

_UMASK = os.umask(0o022)
os.umask(_UMASK)
_AT_FDCWD, _RENAME_EXCHANGE = -100, 2  # <fcntl.h>, <linux/fs.h>
_LIBC = ctypes.CDLL(None, use_errno=True)


def fsync_folder(path: str | os.PathLike) -> None:
    """Flush the folder ``path`` itself (its entries: renames and new files) to disk."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_file(path: str | os.PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    """Flush every file and folder under ``root`` (and ``root``) to disk."""
    for folder, _, files in os.walk(root):
        for name in files:
            _fsync_file(os.path.join(folder, name))
        fsync_folder(folder)


def exchange(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Swap the paths ``a`` and ``b`` (both exist) in one atomic rename; False where the system or
    file system cannot (then nothing moved)."""
    rename = getattr(_LIBC, "renameat2", None)
    if rename is None:
        return False
    if rename(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, f"cannot exchange {a} and {b}: {os.strerror(err)}")


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is flushed to disk and renamed onto
    ``path`` and the folder is flushed, so readers see the old file or the complete new one and the
    new one survives a power cut once this returns."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; published files get the usual mode
    try:
        yield Path(tmp)
        _fsync_file(tmp)
        os.replace(tmp, path)
        fsync_folder(path.parent)
    finally:
        Path(tmp).unlink(missing_ok=True)


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], object]) -> None:
    """Call ``write(fh)`` on a binary file handle and atomically publish the result at ``path``."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        write(fh)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Atomically write ``data`` to ``path``."""
    atomic_write(path, lambda fh: fh.write(data))


def atomic_write_json(path: str | os.PathLike, doc: object) -> None:
    """Atomically write ``doc`` as indented JSON."""
    atomic_write_bytes(path, json.dumps(doc, indent=1).encode())


def atomic_savez(path: str | os.PathLike, **arrays: object) -> None:
    """Atomically write numpy arrays as an ``.npz`` file."""
    atomic_write(path, lambda fh: np.savez(fh, **arrays))


@contextmanager
def atomic_directory(path: str | os.PathLike, staging: str | os.PathLike | None = None) -> Iterator[Path]:
    """Yield a temporary folder in ``staging`` (default: beside ``path``; it must be on the same
    file system); on success its contents are flushed to disk and it replaces ``path`` (exchanged
    with an old folder, which is then removed; see the module), so readers see the old or the new
    folder, never a mix and never none."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    where = Path(staging) if staging is not None else path.parent
    where.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=where, prefix=f".{path.name}.", suffix=".tmp"))
    os.chmod(tmp, 0o777 & ~_UMASK)
    try:
        yield tmp
        _fsync_tree(tmp)
        if not (path.exists() and exchange(tmp, path)):  # tmp holds the old folder after an exchange
            if path.exists():
                old = Path(tempfile.mkdtemp(dir=where, prefix=f".{path.name}.", suffix=".old"))
                os.replace(path, old / path.name)
                os.replace(tmp, path)
                tmp = old
            else:
                os.replace(tmp, path)
        fsync_folder(path.parent)
        if where != path.parent:
            fsync_folder(where)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


@contextmanager
def file_lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive advisory lock on ``path`` (created if needed) for the block."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
