"""Inventory of a raw capture root: which subjects and sequences exist, validated with the readers."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from emdb_core.ingest import layout
from emdb_core.io.audio import read_wav
from emdb_core.io.em_log import read_em_log
from emdb_core.io.errors import InputFileError
from emdb_core.io.openpose import read_openpose_folder
from emdb_core.io.record3d import R3DReader


@dataclass
class SequenceEntry:
    subject: str
    sequence: str
    location: str
    activity: str
    n_frames: int
    em_samples: int
    em_sensors: int
    audio_s: float
    keypoint_frames: int


def discover_sequences(raw_root: Path) -> list[tuple[str, str]]:
    """(subject, sequence) pairs: folders ``P*/<seq>/`` holding a ``meta.json`` and ``phone.r3d``."""
    raw_root = Path(raw_root)
    if not raw_root.is_dir():
        raise InputFileError(raw_root, "raw capture root not found")
    return sorted((p.parent.parent.name, p.parent.name) for p in raw_root.glob("*/*/phone.r3d"))


def sequence_meta(seq: Path) -> dict:
    """A raw sequence's ``meta.json`` (``location``, ``activity`` default to "unknown", "")."""
    try:
        meta = json.loads((seq / layout.META_JSON).read_text())
    except (OSError, ValueError) as exc:
        raise InputFileError(seq / layout.META_JSON, f"unreadable sequence metadata ({exc})") from None
    if not isinstance(meta, dict):
        raise InputFileError(seq / layout.META_JSON, "expected a JSON object")
    return {**meta, "location": str(meta.get("location", "unknown")), "activity": str(meta.get("activity", ""))}


def inspect_sequence(raw_root: Path, subject: str, sequence: str) -> SequenceEntry:
    """Open every raw file of one sequence with its reader (raises InputFileError on bad input)."""
    seq = Path(raw_root) / subject / sequence
    meta = sequence_meta(seq)
    r3d = R3DReader(seq / layout.PHONE_R3D)
    em = read_em_log(seq / layout.EM_LOG)
    audio, rate = read_wav(seq / layout.AUDIO_WAV)
    kps = read_openpose_folder(seq / layout.KEYPOINTS_DIR, r3d.n_frames)
    return SequenceEntry(subject, sequence, meta["location"], meta["activity"],
                         r3d.n_frames, len(em.timestamp_s), len(em.sensor_names), len(audio) / rate,
                         sum(1 for k in kps if k))


def inventory(raw_root: Path) -> list[dict]:
    """One validated row per sequence of ``raw_root``."""
    return [asdict(inspect_sequence(raw_root, s, q)) for s, q in discover_sequences(raw_root)]
