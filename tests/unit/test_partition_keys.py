"""Partition keys are checked against strict patterns wherever they become paths, so no key can
name a folder outside the raw or output root; raw folders with other names are not registered."""

from pathlib import Path

import dagster as dg
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emdb_assets.dagster_sensors import raw_data_sensor
from emdb_assets.io_managers import artefact_path
from emdb_assets.partitions import discovered, register
from emdb_assets.resources import CaptureRoots
from emdb_core.ingest.layout import SEQUENCE_PATTERN, SUBJECT_PATTERN, NamingError, check_subject, split_sequence_key

HOSTILE = ["../P0", "P0/../../etc", "..", ".", "", "P0\x00", "/etc", "P0 ", "P0\n", "ü", "P0/seq", "~root", "P0\\..",
           "-P0", "P" * 65]


@pytest.mark.parametrize("key", HOSTILE)
def test_hostile_subject_keys_are_refused(key):
    with pytest.raises(NamingError, match="subject key"):
        check_subject(key)
    with pytest.raises(NamingError):
        artefact_path(Path("/out"), "phone_pose_accuracy", key, "subject", "npz")


@pytest.mark.parametrize("key", ["P0_../x", "P0_..", "P0_seq/../../x", "../P0_seq", "P0_", "_seq", "P0_seq\x00",
                                 "P0_seq.npz", "P0_" + "s" * 200])
def test_hostile_sequence_keys_are_refused(key):
    with pytest.raises(NamingError):
        split_sequence_key(key)
    with pytest.raises(NamingError):
        artefact_path(Path("/out"), "stage2_fit", key, "sequence", "npz")


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=40))
def test_any_accepted_key_stays_inside_the_root(key):
    root = Path("/data/outputs")
    for level in ("subject", "sequence"):
        try:
            path = artefact_path(root, "a", key, level, "npz")
        except NamingError:
            continue
        assert path.resolve().is_relative_to(root) and ".." not in path.parts
        assert SUBJECT_PATTERN.fullmatch(path.relative_to(root).parts[0])
        if level == "sequence":
            assert SEQUENCE_PATTERN.fullmatch(path.relative_to(root).parts[1])


def test_raw_folders_with_bad_names_are_reported_not_registered(tmp_path):
    for folder in ("P0/00_walk", "P0/seq.01", "P0/seq00_walk", "P 1/00_walk", "P2/00_run", "S3/00_run"):
        (tmp_path / folder).mkdir(parents=True)
        (tmp_path / folder / "phone.r3d").write_bytes(b"")
    assert discovered(tmp_path) == (
        ["P0", "P2"],
        ["P0_00_walk", "P2_00_run"],
        ["P 1/00_walk", "P0/seq.01", "P0/seq00_walk", "S3/00_run"],
    )
    instance = dg.DagsterInstance.ephemeral()
    roots = {"roots": CaptureRoots(raw_root=str(tmp_path))}
    tick = raw_data_sensor(dg.build_sensor_context(instance=instance, resources=roots))  # the tick records its adds
    assert {(r.partitions_def_name, tuple(r.partition_keys)) for r in tick.dynamic_partitions_requests} == {
        ("subject", ("P0", "P2")), ("sequence", ("P0_00_walk", "P2_00_run"))}
    assert register(instance, tmp_path) == (["P0", "P2"], ["P0_00_walk", "P2_00_run"])
    tick = raw_data_sensor(dg.build_sensor_context(instance=instance, resources=roots))
    assert not tick.dynamic_partitions_requests
    assert "rejected ['P 1/00_walk', 'P0/seq.01', 'P0/seq00_walk', 'S3/00_run']" in tick.skip_reason.skip_message
