"""What the public EMDB tools assume of a release (``docs/formats.md``), checked on a release root.

- Under each subject folder ``P{k}/`` only sequence folders ``{NN}_{name}`` (TRAM reads every
  entry as one; EMDB's ``visualize.py`` takes ``int()`` of the part before the first ``_``; WHAM
  and GVHMR split ``name[:2]`` / ``name[3:]``), each with ``{P}_{NN}_{name}_data.pkl``,
  ``images/`` and the video.
- Every float array of the record is float32 (WHAM subtracts float32 predictions from
  ``smpl.trans``); the record has the keys, shapes and types of the format.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from emdb_core.ingest.layout import NamingError, check_sequence, check_subject, sequence_key
from emdb_core.io.emdb_pickle import F32, pickle_name
from emdb_core.io.errors import InputFileError
from emdb_core.io.release_reader import load_sequence


def float_arrays(record: dict[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    """Every floating-point array of a (nested) record, by dotted key."""
    out: dict[str, np.ndarray] = {}
    for k, v in record.items():
        if isinstance(v, dict):
            out.update(float_arrays(v, f"{prefix}{k}."))
        elif isinstance(v, np.ndarray) and np.issubdtype(v.dtype, np.floating):
            out[f"{prefix}{k}"] = v
    return out


def layout_problems(root: Path) -> list[str]:
    """One line per way the release under ``root`` departs from what the public tools assume
    (empty: compatible)."""
    problems = []
    subjects = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("P")) if root.is_dir() else []
    if not subjects:
        return [f"{root}: no subject folders P*/"]
    for subject in subjects:
        try:
            check_subject(subject.name)
        except NamingError as exc:
            problems.append(f"{subject}: {exc}")
        for entry in sorted(subject.iterdir()):
            try:
                check_sequence(entry.name)
                if not entry.is_dir():
                    raise NamingError("not a folder")
            except NamingError as exc:
                problems.append(f"{entry}: not a sequence folder ({exc})")
                continue
            name = sequence_key(subject.name, entry.name)
            missing = [p for p in (pickle_name(name), f"{name}_video.mp4", "images") if not (entry / p).exists()]
            if missing:
                problems.append(f"{entry}: missing {', '.join(missing)}")
                continue
            try:
                record = load_sequence(entry)
            except InputFileError as exc:
                problems.append(str(exc))
                continue
            wide = [k for k, a in float_arrays(record).items() if a.dtype != F32]
            if wide:
                problems.append(f"{entry / pickle_name(name)}: not float32: {', '.join(wide)}")
            if record["name"] != name:
                problems.append(f"{entry}: record name {record['name']!r}, folder says {name!r}")
    return problems
