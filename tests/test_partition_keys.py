"""Partition keys are checked against strict patterns wherever they become paths, so no key can
name a folder outside the raw or output root; raw folders with other names are not registered."""

from pathlib import Path

import dagster as dg
import pytest
from hypothesis import given, settings, strategies as st

from emdb_assets.io_managers import artefact_path
from emdb_assets.partitions import (SEQUENCE_PATTERN, SUBJECT_PATTERN, PartitionKeyError, check_subject, discovered,
                                    register, split_sequence_key)
from emdb_assets.sensors import raw_data_sensor
from emdb_assets.resources import CaptureRoots

HOSTILE = ["../P0", "P0/../../etc", "..", ".", "", "P0\x00", "/etc", "P0 ", "P0\n", "ü", "P0/seq", "~root", "P0\\..",
           "-P0", "P" * 65]


@pytest.mark.parametrize("key", HOSTILE)
def test_hostile_subject_keys_are_refused(key):
    with pytest.raises(PartitionKeyError, match="subject key"):
        check_subject(key)
    with pytest.raises(PartitionKeyError):
        artefact_path(Path("/out"), "phone_pose_accuracy", key, "subject", "npz")


@pytest.mark.parametrize("key", ["P0_../x", "P0_..", "P0_seq/../../x", "../P0_seq", "P0_", "_seq", "P0_seq\x00",
                                 "P0_seq.npz", "P0_" + "s" * 200])
def test_hostile_sequence_keys_are_refused(key):
    with pytest.raises(PartitionKeyError):
        split_sequence_key(key)
    with pytest.raises(PartitionKeyError):
        artefact_path(Path("/out"), "stage2_fit", key, "sequence", "npz")


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=40))
def test_any_accepted_key_stays_inside_the_root(key):
    root = Path("/data/outputs")
    for level in ("subject", "sequence"):
        try:
            path = artefact_path(root, "a", key, level, "npz")
        except PartitionKeyError:
            continue
        assert path.resolve().is_relative_to(root) and ".." not in path.parts
        assert SUBJECT_PATTERN.fullmatch(path.relative_to(root).parts[0])
        if level == "sequence":
            assert SEQUENCE_PATTERN.fullmatch(path.relative_to(root).parts[1])


def test_raw_folders_with_bad_names_are_reported_not_registered(tmp_path):
    for folder in ("P0/seq00_walk", "P0/seq.01", "P 1/seq00_walk", "P2/seq00_run"):
        (tmp_path / folder).mkdir(parents=True)
        (tmp_path / folder / "phone.r3d").write_bytes(b"")
    assert discovered(tmp_path) == (["P0", "P2"], ["P0_seq00_walk", "P2_seq00_run"], ["P 1/seq00_walk", "P0/seq.01"])
    instance = dg.DagsterInstance.ephemeral()
    assert register(instance, tmp_path) == (["P0", "P2"], ["P0_seq00_walk", "P2_seq00_run"])
    context = dg.build_sensor_context(instance=instance, resources={"roots": CaptureRoots(raw_root=str(tmp_path))})
    reason = raw_data_sensor(context)
    assert "rejected ['P 1/seq00_walk', 'P0/seq.01']" in reason.skip_message
