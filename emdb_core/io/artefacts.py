"""The project's own artefact files: arrays as ``.npz`` and tables as Parquet, written atomically
(temporary file + rename), never pickled, and validated on read.

- ``.npz``: every array is stored plain (``allow_pickle=False`` on both sides) beside
  ``__sha256__``, a digest of the names, dtypes, shapes and bytes of all the others. A reader
  recomputes it, so a truncated, bit-flipped or hand-edited file is refused, not silently used.
  zip's own CRC-32 catches most damage first.
- Parquet: page checksums are written and verified; the schema is checked by the caller's reader.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from emdb_core.atomic import atomic_path, atomic_write, file_lock
from emdb_core.io.errors import InputFileError

DIGEST = "__sha256__"


def arrays_digest(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over the sorted names, dtypes, shapes and C-order bytes of ``arrays``."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _plain(name: str, value: object) -> np.ndarray:
    a = np.asarray(value)
    if a.dtype == object:
        raise TypeError(f"array {name!r} has dtype object; artefacts hold plain arrays only (no pickles)")
    return a


def write_arrays(path: str | os.PathLike, arrays: Mapping[str, object]) -> str:
    """Atomically write ``arrays`` with their digest to ``path`` (``.npz``); returns the digest."""
    if DIGEST in arrays:
        raise ValueError(f"{DIGEST} is reserved")
    plain = {k: _plain(k, v) for k, v in arrays.items()}
    digest = arrays_digest(plain)
    atomic_write(path, lambda fh: np.savez(fh, **plain, **{DIGEST: np.asarray(digest)}))
    return digest


def load_npz(path: str | os.PathLike, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """The plain arrays of any ``.npz`` (no pickles), checking that ``required`` ones are present.
    Raises :class:`InputFileError` naming the file."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except Exception as exc:  # noqa: BLE001 -- damaged bytes fail in zipfile, zlib or numpy in many ways
        raise InputFileError(path, f"corrupt .npz ({type(exc).__name__}: {exc})") from None
    try:
        require(arrays, required)
    except KeyError as exc:
        raise InputFileError(path, exc.args[0]) from None
    return arrays


class FromArrays(Protocol):
    """A typed artefact: ``arrays()`` writes it, ``from_arrays`` reads it back (``KeyError`` or
    ``ValueError`` for arrays that do not make one)."""

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> Any: ...


def require(arrays: Mapping[str, np.ndarray], keys: tuple[str, ...]) -> None:
    """``KeyError`` naming the ``keys`` that ``arrays`` lacks."""
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise KeyError(f"missing arrays {missing}")


def read_artefact(path: str | os.PathLike, typ: type[FromArrays]) -> Any:
    """The typed artefact ``typ`` read from ``path`` (:func:`read_arrays`, then ``from_arrays``);
    :class:`InputFileError` naming the file when its arrays do not make one."""
    arrays = read_arrays(path)
    try:
        return typ.from_arrays(arrays)
    except (KeyError, ValueError) as exc:
        raise InputFileError(path, f"not a {typ.__name__} artefact: {exc.args[0] if exc.args else exc}") from None


def read_arrays(path: str | os.PathLike, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """The arrays of an artefact written by :func:`write_arrays`, after checking its digest and
    that ``required`` arrays are present. Raises :class:`InputFileError` naming the file."""
    if not Path(path).is_file():
        raise InputFileError(path, "artefact not found: materialise the asset that writes it first")
    arrays = load_npz(path, required)
    stored = arrays.pop(DIGEST, None)
    if stored is None:
        raise InputFileError(path, "artefact has no checksum: not written by this project's writer", DIGEST)
    if str(stored) != arrays_digest(arrays):
        raise InputFileError(path, "artefact checksum mismatch: the file was changed after it was written", DIGEST)
    return arrays


def write_table(path: str | os.PathLike, table: pa.Table) -> None:
    """Atomically write ``table`` as Parquet with page checksums."""
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, write_page_checksum=True)


def read_table(path: str | os.PathLike, schema: pa.Schema | None = None) -> pa.Table:
    """A Parquet artefact, page checksums verified and, if given, its columns checked against
    ``schema``. Raises :class:`InputFileError` naming the file."""
    path = Path(path)
    try:
        table = pq.read_table(path, page_checksum_verification=True)
    except FileNotFoundError:
        raise InputFileError(path, "artefact not found: materialise the asset that writes it first") from None
    except Exception as exc:  # noqa: BLE001 -- as in read_arrays
        raise InputFileError(path, f"corrupt artefact ({type(exc).__name__}: {exc})") from None
    if schema is not None and not table.schema.equals(schema, check_metadata=False):
        raise InputFileError(path, f"schema {table.schema.names} differs from the expected {schema.names}")
    return table


def cached_arrays(path: str | os.PathLike, key: str,
                  compute: Callable[[], dict[str, np.ndarray]]) -> tuple[dict[str, np.ndarray], bool]:
    """The arrays of the artefact at ``path`` if it was written for ``key`` (a fingerprint of
    everything it is computed from, stored as ``cache_key``); else ``compute()``'s, written
    atomically. Callers sharing ``path`` are serialised by a lock file beside it, so the first
    computes and the others reuse. A damaged file is recomputed. Returns (arrays, reused)."""
    path = Path(path)
    with file_lock(path.with_name(f".{path.name}.lock")):
        if path.is_file():
            try:
                arrays = read_arrays(path, ("cache_key",))
                if str(arrays.pop("cache_key")) == key:
                    return arrays, True
            except InputFileError:
                pass  # damaged or foreign: recompute and replace
        arrays = compute()
        write_arrays(path, {"cache_key": np.asarray(key), **arrays})
        return arrays, False
