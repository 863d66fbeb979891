"""Partitions, and how lineage crosses the levels of the capture.

- ``sequence`` (``P0_00_arm_rotations``, the EMDB name, which names its subject) and ``subject``
  (``P0``): dynamic, registered from the raw root by ``raw_data_sensor`` or
  ``emdb-register-partitions``, so new data needs no code change and the UI offers only keys
  that exist.
- Rig level (``em_source_offsets``): unpartitioned, so it feeds every partition.
- Subject level (``subject_shape``, ``skin_to_sensor_offsets``): partitioned by **sequence**, and
  computed once per subject. The first partition of a subject computes the artefact
  ``P{k}/….npz``, keyed by a fingerprint of its inputs; the subject's other sequences find the
  key and reuse it. A lock file serialises concurrent partitions. ``raw_subject_studio`` gives
  every sequence its subject's raw fingerprint, so changing one subject's files marks exactly that
  subject's sequences stale, through Dagster's own data versions.
  - Why not partition them by ``subject``: Dagster (1.13) maps between two dynamic partition sets
    only with built-in mappings. None of them is "sequence → its subject"; custom PartitionMappings
    are deprecated, invisible to the UI and ignored by automation.
  - Why not a ``subject × sequence`` MultiPartitionsDefinition: it would offer every combination,
    nearly all of them nonexistent (10 subjects × 81 sequences = 810 keys for 81 recordings), and
    backfills over them would fail.
- Per-subject evaluations that feed nothing per sequence (``phone_pose_accuracy``): ``subject``.
- Dataset level (reports, splits, release): unpartitioned, depending on all sequence partitions.

Keys follow EMDB's naming rule (:mod:`emdb_core.ingest.layout`: subjects ``P{k}``, sequence
folders ``{NN}_{name}``, keys ``{subject}_{sequence}``) and are checked wherever they become paths:
no key, registered or typed into the UI, can name a folder outside the raw or output root. Raw
folders with other names are not registered; the sensor reports them.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import dagster as dg

from emdb_assets.setup_check import setup_problem
from emdb_core.body.model import SMPL_DIR_ENV
from emdb_core.help_text import plain
from emdb_core.ingest.inventory import discover_sequences
from emdb_core.ingest.layout import NamingError, sequence_key

subject_partitions = dg.DynamicPartitionsDefinition(name="subject")
sequence_partitions = dg.DynamicPartitionsDefinition(name="sequence")


def sequence_keys(instance: dg.DagsterInstance) -> list[str]:
    """The registered sequence partition keys, sorted."""
    return sorted(instance.get_dynamic_partitions(sequence_partitions.name))


def discovered(raw_root: Path) -> tuple[list[str], list[str], list[str]]:
    """Subject and sequence partition keys present under ``raw_root``, and the raw
    ``subject/sequence`` folders rejected for their names."""
    keys, rejected = [], []
    for subject, sequence in discover_sequences(raw_root):
        try:
            keys.append((subject, sequence_key(subject, sequence)))
        except NamingError:
            rejected.append(f"{subject}/{sequence}")
    return sorted({s for s, _ in keys}), [k for _, k in keys], rejected


def unregistered(instance: dg.DagsterInstance, raw_root: Path) -> tuple[list[str], list[str]]:
    """The subject and sequence keys found under ``raw_root`` that the instance lacks."""
    subjects, sequences, _ = discovered(raw_root)
    return tuple([k for k in keys if k not in set(instance.get_dynamic_partitions(definition.name))]
                 for definition, keys in ((subject_partitions, subjects), (sequence_partitions, sequences)))


def register(instance: dg.DagsterInstance, raw_root: Path) -> tuple[list[str], list[str]]:
    """Add the partitions found under ``raw_root`` that the instance lacks; returns the new keys."""
    subjects, sequences = unregistered(instance, raw_root)
    for definition, add in ((subject_partitions, subjects), (sequence_partitions, sequences)):
        if add:
            instance.add_dynamic_partitions(definition.name, add)
    return subjects, sequences


def main(argv: list[str] | None = None) -> None:
    """``emdb-register-partitions``: check the set-up (``DAGSTER_HOME``, the raw root, the body
    model), register the raw root's subjects and sequences and print them. A bad set-up is one
    line on stderr and exit code 2, before anything runs."""
    ap = argparse.ArgumentParser(description=plain(main.__doc__),
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--raw-root", type=Path, default=Path(os.environ.get("EMDB_RAW_ROOT", "data/raw")),
                    help="raw capture root (env EMDB_RAW_ROOT)")
    ap.add_argument("--smpl-dir", default=os.environ.get(SMPL_DIR_ENV, ""),
                    help=f"SMPL model folder (env {SMPL_DIR_ENV}; empty: the embedded procedural model)")
    a = ap.parse_args(argv)
    problem = setup_problem(a.raw_root, None, a.smpl_dir)
    if problem:
        ap.exit(2, f"emdb-register-partitions: {problem}\n")
    register(dg.DagsterInstance.get(), a.raw_root)
    subjects, sequences, rejected = discovered(a.raw_root)
    print("subjects:", " ".join(subjects))
    print("sequences:", " ".join(sequences))
    if rejected:
        print("rejected folder names:", " ".join(rejected))


if __name__ == "__main__":
    main()
