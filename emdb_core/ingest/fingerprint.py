"""Content fingerprints of raw data folders (the data versions of the raw assets).

A folder's fingerprint is the SHA-256 over the relative paths and bytes of its files. At EMDB's
scale (81 sequences, hundreds of GB of RGB-D) hashing every byte on every observation takes tens
of minutes, so :class:`FingerprintCache` keeps each folder's fingerprint beside a signature of its
listing: every file's relative path, size, modification and status-change times (ns) and inode.
Any write to a file changes its status-change time (which no tool can set back), and adding,
removing or renaming one changes the listing, so a folder whose signature is unchanged has the
same bytes; only a changed folder is hashed again.
"""

from __future__ import annotations

import hashlib
import os
import sqlite3
from contextlib import closing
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


def _files(folder: Path) -> list[tuple[tuple[str, ...], os.DirEntry]]:
    """Every file below ``folder`` as (its relative path's parts, its entry), sorted by those parts.
    Links are followed as the readers follow them (a method's predictions or a subject's folder
    may be a link to another disk); a link back to a folder above it (a loop) is not entered, and
    a link that leads nowhere (broken, or to itself) is skipped."""
    found: list[tuple[tuple[str, ...], os.DirEntry]] = []
    todo: list[tuple[tuple[str, ...], str, frozenset[tuple[int, int]]]] = [((), str(folder), frozenset())]
    while todo:
        parts, where, above = todo.pop()
        st = os.stat(where)
        above = above | {(st.st_dev, st.st_ino)}
        with os.scandir(where) as entries:
            for e in entries:
                kind = _kind(e)
                if kind == "dir":
                    target = os.stat(e.path)
                    if (target.st_dev, target.st_ino) not in above:
                        todo.append(((*parts, e.name), e.path, above))
                elif kind == "file":
                    found.append(((*parts, e.name), e))
    return sorted(found, key=lambda item: item[0])


def _kind(entry: os.DirEntry) -> str | None:
    """"dir" or "file" for ``entry`` or what its link leads to; None for anything else, and for a
    link that leads nowhere (broken, or ELOOP: a link to itself, two links to each other)."""
    try:
        return "dir" if entry.is_dir() else "file" if entry.is_file() else None
    except OSError:
        return None


def _relative(parts: tuple[str, ...]) -> bytes:
    """A relative path's bytes as the file system holds them (a name need not be UTF-8)."""
    return os.fsencode(os.path.join(*parts))


def folder_fingerprint(folder: Path) -> str:
    """SHA-256 over the relative paths and bytes of every file below ``folder`` (sorted)."""
    h = hashlib.sha256()
    for parts, entry in _files(folder):
        h.update(_relative(parts) + b"\0")
        _update(h, Path(entry.path))
    return h.hexdigest()


def listing_signature(folder: Path) -> str:
    """SHA-256 over every file's relative path, size, modification and status-change times and
    inode below ``folder``: equal while no file was written, added, removed or renamed."""
    h = hashlib.sha256()
    for parts, entry in _files(folder):
        st = entry.stat()
        h.update(_relative(parts) + f"\0{st.st_size}\0{st.st_mtime_ns}\0{st.st_ctime_ns}\0{st.st_ino}\n".encode())
    return h.hexdigest()


class FingerprintCache:
    """:func:`folder_fingerprint` of folders, kept in the SQLite file ``path`` with each folder's
    :func:`listing_signature`; safe for processes side by side (SQLite's locking). A cache that
    cannot be read or written is bypassed: the fingerprint is then computed in full."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def _execute(self, sql: str, args: tuple[str, ...]) -> list[tuple[str, ...]]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with closing(sqlite3.connect(self.path, timeout=60)) as db, db:  # commits, then closes
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("CREATE TABLE IF NOT EXISTS folders (folder TEXT PRIMARY KEY, signature TEXT, fingerprint TEXT)")
            return db.execute(sql, args).fetchall()

    def fingerprint(self, folder: Path) -> str:
        """``folder``'s fingerprint: the cached one while its listing's signature is unchanged."""
        folder = Path(folder)
        key, signature = str(folder.resolve()), listing_signature(folder)
        try:
            rows = self._execute("SELECT signature, fingerprint FROM folders WHERE folder = ?", (key,))
        except (sqlite3.Error, OSError):
            return folder_fingerprint(folder)
        if rows and rows[0][0] == signature:
            return rows[0][1]
        value = folder_fingerprint(folder)
        if listing_signature(folder) == signature:  # not written while it was hashed
            try:
                self._execute("INSERT OR REPLACE INTO folders VALUES (?, ?, ?)", (key, signature, value))
            except (sqlite3.Error, OSError):
                pass  # a cache that cannot be written only costs the next observation a full hash
        return value


