"""EM sensor logs: a documented, versioned columnar schema in Parquet or CSV.

Schema ``emdb-em-log`` version 1, one row per sensor sample (long format; a lost wireless packet
is a missing row):

| column      | type    | meaning                                                       |
|-------------|---------|---------------------------------------------------------------|
| timestamp_s | float64 | sample time on the EM system's own clock [s]                  |
| sensor_id   | int16   | index into the sensor names (file metadata ``sensor_names``) |
| px, py, pz  | float64 | position relative to the EM source (EM-local frame) [m]       |
| qw,qx,qy,qz | float64 | orientation relative to the source, unit quaternion (w first) |
| quality     | float32 | optional signal quality in [0, 1]                             |

Parquet files carry ``emdb_schema``, ``emdb_schema_version`` and ``sensor_names`` (JSON) in the
schema metadata; CSV files carry the same as ``# key: value`` header lines.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from emdb_core.atomic import atomic_path, atomic_write_bytes
from emdb_core.io.errors import InputFileError

SCHEMA_NAME = "emdb-em-log"
SCHEMA_VERSION = 1
COLUMNS = ("timestamp_s", "sensor_id", "px", "py", "pz", "qw", "qx", "qy", "qz")
OPTIONAL = ("quality",)


@dataclass
class EMLog:
    """Samples in the EM-local frame. ``timestamp_s`` (N,), ``sensor_id`` (N,), ``p`` (N, 3) [m],
    ``q_wxyz`` (N, 4), ``quality`` (N,) or None; ``sensor_names`` indexes ``sensor_id``."""

    timestamp_s: np.ndarray
    sensor_id: np.ndarray
    p: np.ndarray
    q_wxyz: np.ndarray
    sensor_names: list[str]
    quality: np.ndarray | None = None

    def table(self) -> pa.Table:
        cols = {
            "timestamp_s": pa.array(self.timestamp_s, pa.float64()),
            "sensor_id": pa.array(self.sensor_id.astype(np.int16), pa.int16()),
        }
        for i, c in enumerate("xyz"):
            cols[f"p{c}"] = pa.array(self.p[:, i], pa.float64())
        for i, c in enumerate("wxyz"):
            cols[f"q{c}"] = pa.array(self.q_wxyz[:, i], pa.float64())
        if self.quality is not None:
            cols["quality"] = pa.array(self.quality.astype(np.float32), pa.float32())
        meta = {"emdb_schema": SCHEMA_NAME, "emdb_schema_version": str(SCHEMA_VERSION),
                "sensor_names": json.dumps(self.sensor_names)}
        return pa.table(cols).replace_schema_metadata(meta)


def write_em_log(path: str | os.PathLike, log: EMLog) -> None:
    """Write ``log`` as Parquet (``.parquet``) or CSV (``.csv``), atomically."""
    path = Path(path)
    table = log.table()
    if path.suffix == ".parquet":
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp, compression="zstd")
    elif path.suffix == ".csv":
        buf = io.BytesIO()
        pacsv.write_csv(table, buf)
        header = "".join(f"# {k.decode()}: {v.decode()}\n" for k, v in table.schema.metadata.items())
        atomic_write_bytes(path, header.encode() + buf.getvalue())
    else:
        raise ValueError(f"{path}: EM logs are .parquet or .csv")


def read_em_log(path: str | os.PathLike) -> EMLog:
    """Read and validate an EM log; raises :class:`InputFileError` naming file, field and problem."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "file not found")
    try:
        if path.suffix == ".parquet":
            table = pq.read_table(path)
            meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
        elif path.suffix == ".csv":
            raw = path.read_bytes()
            lines = raw.split(b"\n")
            meta = {}
            n_header = 0
            for line in lines:
                if not line.startswith(b"#"):
                    break
                key, _, value = line[1:].decode("utf-8").strip().partition(": ")
                meta[key] = value
                n_header += 1
            body = b"\n".join(lines[n_header:])
            table = pacsv.read_csv(io.BytesIO(body))
        else:
            raise InputFileError(path, "unknown EM log extension (expected .parquet or .csv)")
    except InputFileError:
        raise
    except Exception as exc:  # noqa: BLE001 - any decoding failure is bad input
        raise InputFileError(path, f"cannot parse ({type(exc).__name__}: {exc})") from None
    if meta.get("emdb_schema") != SCHEMA_NAME:
        raise InputFileError(path, f"not an EM log (schema '{meta.get('emdb_schema')}')", "emdb_schema")
    if meta.get("emdb_schema_version") != str(SCHEMA_VERSION):
        raise InputFileError(path, f"unsupported version {meta.get('emdb_schema_version')}", "emdb_schema_version")
    try:
        names = json.loads(meta["sensor_names"])
    except Exception:  # noqa: BLE001 - any malformed sensor-name field is the same bad file
        raise InputFileError(path, "missing or malformed sensor names", "sensor_names") from None
    if (not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names)
            or len(set(names)) != len(names)):
        raise InputFileError(path, f"sensor names must be a non-empty list of distinct names, got {names!r}",
                             "sensor_names")
    for c in COLUMNS:
        if c not in table.column_names:
            raise InputFileError(path, "missing column", c)
    if table.num_rows == 0:
        raise InputFileError(path, "no samples (zero rows)")
    cols = {}
    for c in COLUMNS + OPTIONAL:
        if c in table.column_names:
            arr = table.column(c).to_numpy(zero_copy_only=False)
            if not np.issubdtype(arr.dtype, np.number):
                raise InputFileError(path, f"non-numeric values ({arr.dtype})", c)
            if not np.all(np.isfinite(arr)):
                raise InputFileError(path, "NaN or infinite values", c)
            cols[c] = arr
    sid = cols["sensor_id"].astype(np.int64)
    if np.any(sid != cols["sensor_id"]):
        raise InputFileError(path, "sensor ids are not integers", "sensor_id")
    if sid.min() < 0 or sid.max() >= len(names):
        raise InputFileError(path, f"sensor ids outside [0, {len(names)})", "sensor_id")
    q = np.stack([cols[f"q{c}"] for c in "wxyz"], axis=1).astype(np.float64)
    norm = np.linalg.norm(q, axis=1)
    if np.abs(norm - 1).max() > 1e-3:
        raise InputFileError(path, f"quaternions are not unit (|q| up to {norm.max():.4f})", "qw..qz")
    p = np.stack([cols[f"p{c}"] for c in "xyz"], axis=1).astype(np.float64)
    if np.abs(p).max() > 10.0:
        raise InputFileError(path, f"position {np.abs(p).max():.1f} m is out of EM range (10 m)", "px..pz")
    t = cols["timestamp_s"].astype(np.float64)
    for s in np.unique(sid):
        ts = t[sid == s]
        if np.any(np.diff(ts) == 0):
            raise InputFileError(path, f"sensor {s} has two samples at timestamp {ts[1:][np.diff(ts) == 0][0]} s",
                                 "timestamp_s")
        if np.any(np.diff(ts) < 0):
            raise InputFileError(path, f"timestamps of sensor {s} are not strictly increasing", "timestamp_s")
    quality = cols.get("quality")
    return EMLog(t, sid, p, q / norm[:, None], list(names), None if quality is None else quality.astype(np.float32))
