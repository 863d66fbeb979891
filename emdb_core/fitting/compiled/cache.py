"""numba's on-disk cache, keyed by the source of every kernel module of a package.

numba keys each cached function on its own file's modification time and size, so a kernel that
inlines or calls a helper of another module keeps running the old helper after that module is
edited. Compiling a package's kernels inside :func:`source_keyed_cache` puts their cache in a
folder named after a hash of all of the package's Python sources: an edit of any of them gives a
new folder, so every kernel compiles again, and folders of older sources are removed.

The cache lives under numba's ``NUMBA_CACHE_DIR`` if the user set one, else in the package's
``__pycache__``. Where that folder cannot be written, numba falls back to its own per-file cache
(``__pycache__`` beside each module, or the user-wide one).
"""

from __future__ import annotations

import hashlib
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from numba.core import config

PREFIX = "numba-"


def source_key(package_dir: Path) -> str:
    """A hash (16 hex digits) of the names and contents of the ``*.py`` files in ``package_dir``."""
    digest = hashlib.sha256()
    for path in sorted(Path(package_dir).glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


@contextmanager
def source_keyed_cache(package_dir: Path) -> Iterator[Path]:
    """numba caches the functions decorated (imported) inside this block in a folder keyed by
    :func:`source_key` of ``package_dir``; yields that folder."""
    base = Path(config.CACHE_DIR) if config.CACHE_DIR else Path(package_dir) / "__pycache__"
    folder = base / f"{PREFIX}{Path(package_dir).name}-{source_key(package_dir)}"
    for stale in base.glob(f"{PREFIX}{Path(package_dir).name}-*"):
        if stale != folder:
            shutil.rmtree(stale, ignore_errors=True)  # another process may still read it: never an error
    previous = config.CACHE_DIR
    config.CACHE_DIR = str(folder)
    try:
        yield folder
    finally:
        config.CACHE_DIR = previous
