"""Partitions: subjects (``P0``) and sequences (``P0_seq00_arm_rotations``, the EMDB name), both
dynamic and registered from the raw root (by the sensor or ``emdb-register-partitions``), so new
data needs no code change. Each sequence key names its subject."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import dagster as dg

from emdb_core.ingest.inventory import discover_sequences

subject_partitions = dg.DynamicPartitionsDefinition(name="subject")
sequence_partitions = dg.DynamicPartitionsDefinition(name="sequence")


def sequence_key(subject: str, sequence: str) -> str:
    return f"{subject}_{sequence}"


def split_sequence_key(key: str) -> tuple[str, str]:
    """(subject, sequence folder) of a sequence partition key."""
    subject, _, sequence = key.partition("_")
    if not subject or not sequence:
        raise ValueError(f"sequence partition key {key!r} is not '<subject>_<sequence>'")
    return subject, sequence


def discovered(raw_root: Path) -> tuple[list[str], list[str]]:
    """Subject and sequence partition keys present under ``raw_root``."""
    pairs = discover_sequences(raw_root)
    return sorted({s for s, _ in pairs}), [sequence_key(s, q) for s, q in pairs]


def register(instance: dg.DagsterInstance, raw_root: Path) -> tuple[list[str], list[str]]:
    """Add the partitions found under ``raw_root`` that the instance lacks; returns the new keys."""
    subjects, sequences = discovered(raw_root)
    new = []
    for definition, keys in ((subject_partitions, subjects), (sequence_partitions, sequences)):
        have = set(instance.get_dynamic_partitions(definition.name))
        add = [k for k in keys if k not in have]
        if add:
            instance.add_dynamic_partitions(definition.name, add)
        new.append(add)
    return new[0], new[1]


def main(argv: list[str] | None = None) -> None:
    """``emdb-register-partitions``: register the raw root's subjects and sequences and print them."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--raw-root", type=Path, default=Path(os.environ.get("EMDB_RAW_ROOT", "data/raw")))
    a = ap.parse_args(argv)
    register(dg.DagsterInstance.get(), a.raw_root)
    subjects, sequences = discovered(a.raw_root)
    print("subjects:", " ".join(subjects))
    print("sequences:", " ".join(sequences))


if __name__ == "__main__":
    main()
