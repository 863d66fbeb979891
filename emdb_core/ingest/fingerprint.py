"""Content fingerprints of raw data folders (the data versions of the raw assets)."""

from __future__ import annotations

import hashlib
from pathlib import Path


def _update(h: hashlib._Hash, path: Path, chunk: int = 1 << 20) -> None:
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)


def file_sha256(path: Path) -> str:
    """SHA-256 of one file's bytes."""
    h = hashlib.sha256()
    _update(h, Path(path))
    return h.hexdigest()


def folder_fingerprint(folder: Path) -> str:
    """SHA-256 over the relative paths and bytes of every file below ``folder`` (sorted)."""
    h = hashlib.sha256()
    for path in sorted(p for p in Path(folder).rglob("*") if p.is_file()):
        h.update(str(path.relative_to(folder)).encode() + b"\0")
        _update(h, path)
    return h.hexdigest()
