"""Raw inputs as observable source assets: their data version is the content hash of their files,
so changing one subject's raw files marks exactly that subject's downstream partitions stale."""

import dagster as dg

from emdb_assets.partitions import sequence_partitions, split_sequence_key, subject_partitions
from emdb_assets.resources import CaptureRoots
from emdb_core.ingest.fingerprint import folder_fingerprint

SUBJECT_FOLDERS = ("studio", "calibration")


@dg.observable_source_asset(group_name="raw")
def raw_rig_recording(roots: CaptureRoots) -> dg.DataVersion:
    """The rig's Apriltag recording (images, EM log, cameras)."""
    return dg.DataVersion(folder_fingerprint(roots.raw / "rig" / "apriltag_recording"))


@dg.observable_source_asset(group_name="raw", partitions_def=subject_partitions)
def raw_subject_studio(context: dg.OpExecutionContext, roots: CaptureRoots) -> dg.DataVersionsByPartition:
    """Each subject's studio scan and body-calibration recording."""
    return dg.DataVersionsByPartition({
        s: "-".join(folder_fingerprint(roots.raw / s / f)[:32] for f in SUBJECT_FOLDERS)
        for s in context.instance.get_dynamic_partitions(subject_partitions.name)})


@dg.observable_source_asset(group_name="raw", partitions_def=sequence_partitions)
def raw_sequence(context: dg.OpExecutionContext, roots: CaptureRoots) -> dg.DataVersionsByPartition:
    """Each sequence's EM log, phone recording, audio, keypoints and masks."""
    versions = {}
    for key in context.instance.get_dynamic_partitions(sequence_partitions.name):
        subject, sequence = split_sequence_key(key)
        versions[key] = folder_fingerprint(roots.raw / subject / sequence)
    return dg.DataVersionsByPartition(versions)
