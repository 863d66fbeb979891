"""The raw sources' observation at EMDB's scale: a full hash of every raw byte against the
fingerprint cache (:class:`emdb_core.ingest.fingerprint.FingerprintCache`).

Writes an EMDB-sized raw root of sparse files (by default as the supplementary's Tables 5 and 6
give EMDB: 81 sequences of 10 subjects, 104,963 frames; ``--gb`` per sequence of RGB-D in
``phone.r3d``, by default 3 GB, 243 GB in all, which sparse files keep off the disk) with a
keypoint file and a mask per frame,
then times what the ``raw_sequence`` observation does for every sequence: the full hash (no cache),
the cache's first pass (it hashes everything once), a pass with nothing changed, and one after a
file of one sequence was rewritten. Writes ``benchmarks/results/raw_observation.md``.

    .venv/bin/python benchmarks/raw_observation.py [--gb 3] [--sequences 81] [--frames 104963] [--work DIR]
        [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from support.results import REPO, write_results
from support.runs import scratch

from emdb_core.ingest import layout
from emdb_core.ingest.fingerprint import FingerprintCache, folder_fingerprint

SUBJECTS, SEQUENCES, FRAMES = 10, 81, 104_963  # EMDB (supplementary, Tables 5 and 6)
AUDIO_BYTES = 4_000_000  # 16-bit mono at 48 kHz for a 43 s sequence
MASK_BYTES, KEYPOINT_BYTES = 20_000, 3_000


def _sparse(path: Path, size: int) -> None:
    with open(path, "wb") as fh:
        fh.truncate(size)


def write_raw_root(root: Path, gb_per_sequence: float, sequences: int, frames_total: int) -> list[Path]:
    """The sequence folders of a raw root of sparse files under ``root``: ``sequences`` of
    :data:`SUBJECTS` subjects, ``frames_total`` frames in all."""
    folders = []
    for s in range(sequences):
        folder = root / f"P{s % SUBJECTS}" / layout.sequence_folder(s // SUBJECTS, "capture")
        frames = frames_total // sequences + (s < frames_total % sequences)
        for sub in (layout.KEYPOINTS_DIR, layout.MASKS_DIR):
            (folder / sub).mkdir(parents=True)
        _sparse(folder / layout.PHONE_R3D, int(gb_per_sequence * 1e9))
        _sparse(folder / layout.AUDIO_WAV, AUDIO_BYTES)
        (folder / layout.EM_LOG).write_bytes(os.urandom(1_000_000))
        (folder / layout.META_JSON).write_text('{"fps": 30}')
        for f in range(frames):
            (folder / layout.KEYPOINTS_DIR / f"{f:012d}_keypoints.json").write_bytes(os.urandom(KEYPOINT_BYTES))
            _sparse(folder / layout.MASKS_DIR / layout.mask_name(f), MASK_BYTES)
        folders.append(folder)
    return folders


def _timed(fingerprint, folders: list[Path]) -> tuple[float, list[str]]:
    start = time.perf_counter()
    values = [fingerprint(f) for f in folders]
    return time.perf_counter() - start, values


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gb", type=float, default=3.0, help="RGB-D per sequence [GB] (sparse)")
    ap.add_argument("--sequences", type=int, default=SEQUENCES)
    ap.add_argument("--frames", type=int, default=FRAMES, help="frames of all sequences")
    ap.add_argument("--work", type=Path, default=None, help="where the raw root goes (removed after)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "raw_observation.md")
    args = ap.parse_args()
    with scratch(args.work, "raw_observation.") as work:
        start = time.perf_counter()
        folders = write_raw_root(work / "raw", args.gb, args.sequences, args.frames)
        files = sum(1 for f in folders for p in f.rglob("*") if p.is_file())
        print(f"raw root: {len(folders)} sequences, {files} files, written in {time.perf_counter() - start:.0f} s")
        cache = FingerprintCache(work / "outputs" / "cache" / "raw_fingerprints.sqlite")
        full, truth = _timed(folder_fingerprint, folders)
        print(f"full hash: {full:.0f} s")
        first, values = _timed(cache.fingerprint, folders)
        warm, again = _timed(cache.fingerprint, folders)
        k = len(folders) // 2
        (folders[k] / layout.EM_LOG).write_bytes(os.urandom(1_000_000))
        changed, after = _timed(cache.fingerprint, folders)
        others = [i for i in range(len(folders)) if i != k]
        assert values == truth == again and after[k] != truth[k] and all(after[i] == truth[i] for i in others)
        total_gb = len(folders) * args.gb + files * 1e-9 * (MASK_BYTES + KEYPOINT_BYTES) / 2
        rows = [("full hash of every byte (before)", full), ("cache, first pass (hashes everything)", first),
                ("cache, nothing changed (after)", warm),
                ("cache, one sequence's EM log rewritten", changed)]
        table = "\n".join(f"| {name} | {seconds:.1f} | {full / seconds:.0f}× |" for name, seconds in rows)
        subjects = min(SUBJECTS, len(folders))
        write_results(args.out, f"""The `raw_sequence` observation of a raw root of {len(folders)} sequences of \
{subjects} subjects, {args.frames:,} frames, {files:,} files, about {total_gb:.0f} GB (sparse files: {args.gb:g} GB \
of RGB-D per sequence, a keypoint file and a mask per frame). Every pass gave the full hash's fingerprints (the \
rewritten sequence's changed, no other's).

| observation | seconds | speed-up |
|---|---|---|
{table}
""")
        print(table)


if __name__ == "__main__":
    main()
