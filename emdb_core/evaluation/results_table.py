"""Evaluation results as one long Parquet table: a row per (protocol, method, sequence, metric,
index) with ``kind`` "frame" (pooled over frames) or "sequence" (one value per sequence)."""

from __future__ import annotations

import os

import numpy as np
import pyarrow as pa

from emdb_core.evaluation.protocols import SequenceMetrics
from emdb_core.io.artefacts import read_table

COLUMNS = ("protocol", "method", "sequence", "metric", "kind", "index", "value")
Results = dict[tuple[str, str], list[SequenceMetrics]]  # (protocol, method) -> per-sequence results


SCHEMA = pa.schema(
    [(c, pa.int64() if c == "index" else pa.float64() if c == "value" else pa.string()) for c in COLUMNS]
)


def to_table(results: Results) -> pa.Table:
    keys: list[tuple[str, ...]] = []
    values: list[np.ndarray] = []
    for (protocol, method), seqs in results.items():
        for r in seqs:
            for kind, metrics in (("frame", r.per_frame), ("sequence", r.per_sequence)):
                for k, v in metrics.items():
                    keys.append((protocol, method, r.name, k, kind))
                    values.append(np.atleast_1d(np.asarray(v, np.float64)))
    counts = np.array([len(v) for v in values], np.int64)
    cols = {c: np.repeat(np.array([k[i] for k in keys], dtype=object), counts) if keys else np.zeros(0, object)
            for i, c in enumerate(COLUMNS[:5])}
    cols["index"] = np.concatenate([np.arange(n) for n in counts]) if keys else np.zeros(0, np.int64)
    cols["value"] = np.concatenate(values) if keys else np.zeros(0)
    return pa.table({c: pa.array(cols[c], type=SCHEMA.field(c).type) for c in COLUMNS}, schema=SCHEMA)


def from_table(table: pa.Table) -> Results:
    cols = {c: table.column(c).to_numpy(zero_copy_only=False) for c in COLUMNS}
    key = np.stack([cols[c].astype(str) for c in COLUMNS[:5]], axis=1)
    groups, inverse = np.unique(key, axis=0, return_inverse=True)
    order = np.lexsort((cols["index"], inverse.reshape(-1)))
    starts = np.searchsorted(inverse.reshape(-1)[order], np.arange(len(groups)))
    chunks = np.split(cols["value"][order], starts[1:])
    out: dict[tuple[str, str], dict[str, SequenceMetrics]] = {}
    for (p, m, s, k, kind), v in zip(groups.tolist(), chunks):
        r = out.setdefault((p, m), {}).setdefault(s, SequenceMetrics(s))
        if kind == "frame":
            r.per_frame[k] = v
        else:
            r.per_sequence[k] = float(v[0])
    return {key: list(v.values()) for key, v in out.items()}


def read_results(path: str | os.PathLike) -> Results:
    """The results of a table artefact (see :func:`emdb_core.io.artefacts.read_table`)."""
    return from_table(read_table(path, SCHEMA))


def merge(parts: list[Results]) -> Results:
    """Concatenate the per-sequence results of several tables."""
    out: Results = {}
    for part in parts:
        for key, seqs in part.items():
            out.setdefault(key, []).extend(seqs)
    return out
