"""Raw inputs as observable source assets: their data version is the content hash of their files,
so changing one subject's raw files marks exactly that subject's downstream partitions stale, and
switching the body model (``EMDB_SMPL_DIR``) exactly the assets that pose a body.

``raw_subject_studio`` is keyed by sequence (see :mod:`emdb_assets.partitions`): every sequence
of a subject carries that subject's fingerprint, so the subject-level calibration feeds exactly
the subject's own sequences.

The observation schedules observe them every quarter hour, all partitions in one run per job
(:mod:`emdb_assets.schedules`); ``emdb-run`` observes them before it plans; the methods'
predictions, by the nightly schedule."""

from collections.abc import Callable
from pathlib import Path

import dagster as dg

from emdb_assets.partitions import sequence_partitions, subject_partitions
from emdb_assets.resources import BodyModelResource, CaptureRoots
from emdb_core.ingest import layout
from emdb_core.ingest.fingerprint import file_sha256
from emdb_core.ingest.layout import check_subject, split_sequence_key

SUBJECT_FOLDERS = (layout.STUDIO_DIR, layout.CALIBRATION_DIR)


MISSING = "missing"  # the data version of a registered partition whose raw folder is gone


def observed(roots: CaptureRoots, folder: Path, log: Callable[[str], None] = lambda _: None) -> str:
    """``folder``'s fingerprint, or :data:`MISSING` (said to ``log``) when it is not there: one
    partition's missing folder is that partition's to report, not every observation's failure."""
    if folder.is_dir():
        return roots.fingerprint(folder)
    log(f"{folder} is missing: its partitions are observed as '{MISSING}'")
    return MISSING


def subject_fingerprint(roots: CaptureRoots, subject: str, log: Callable[[str], None] = lambda _: None) -> str:
    """Content hash of a subject's studio scan, body-calibration recording and ``subject.json``."""
    parts = [observed(roots, roots.raw / subject / f, log)[:32] for f in SUBJECT_FOLDERS]
    info = roots.raw / subject / layout.SUBJECT_JSON
    return "-".join(parts + [file_sha256(info)[:16] if info.is_file() else MISSING])


def predictions_version(roots: CaptureRoots) -> str:
    """The content fingerprint of the external methods' predictions folder ("none" while there is none)."""
    return roots.fingerprint(roots.predictions) if roots.predictions.is_dir() else "none"


@dg.observable_source_asset(group_name="raw")
def method_predictions(roots: CaptureRoots) -> dg.DataVersion:
    """External methods' predictions under ``EMDB_PREDICTIONS_ROOT`` (project ``.npz`` or HybrIK's
    layout, :mod:`emdb_core.evaluation.predictions`), which the EMDB1/EMDB2 evaluations score beside
    our fits: a method dropped into the folder shows as a new data version, and the evaluations as
    stale. The nightly schedule observes it (:mod:`emdb_assets.schedules`)."""
    return dg.DataVersion(predictions_version(roots))


@dg.observable_source_asset(group_name="raw")
def body_model_files(body_model: BodyModelResource) -> dg.DataVersion:
    """The body model's files: real SMPL from ``EMDB_SMPL_DIR``, else the embedded procedural model.
    Version: the SMPL files' content hash (the generator version for the procedural model); a bad
    SMPL folder fails the observation with what was looked for and where SMPL is obtained."""
    return dg.DataVersion(body_model.version())


@dg.observable_source_asset(group_name="raw")
def raw_rig_recording(roots: CaptureRoots) -> dg.DataVersion:
    """The rig's Apriltag recording (images, EM log, cameras)."""
    return dg.DataVersion(roots.fingerprint(roots.raw / layout.RIG_DIR / layout.APRILTAG_RECORDING_DIR))


@dg.observable_source_asset(group_name="raw",
                            partitions_def=sequence_partitions)
def raw_subject_studio(context: dg.OpExecutionContext, roots: CaptureRoots) -> dg.DataVersionsByPartition:
    """The studio scan and body-calibration recording of each sequence's subject."""
    by_subject: dict[str, str] = {}
    versions = {}
    for key in context.instance.get_dynamic_partitions(sequence_partitions.name):
        subject, _ = split_sequence_key(key)
        if subject not in by_subject:
            by_subject[subject] = subject_fingerprint(roots, subject, context.log.warning)
        versions[key] = by_subject[subject]
    return dg.DataVersionsByPartition(versions)


@dg.observable_source_asset(group_name="raw",
                            partitions_def=subject_partitions)
def raw_phone_tag(context: dg.OpExecutionContext, roots: CaptureRoots) -> dg.DataVersionsByPartition:
    """Each subject's phone-with-Apriltag recording (studio images, ARKit poses)."""
    return dg.DataVersionsByPartition({s: observed(roots, roots.raw / check_subject(s) / layout.PHONE_TAG_DIR,
                                                   context.log.warning)
                                       for s in context.instance.get_dynamic_partitions(subject_partitions.name)})


@dg.observable_source_asset(group_name="raw",
                            partitions_def=sequence_partitions)
def raw_sequence(context: dg.OpExecutionContext, roots: CaptureRoots) -> dg.DataVersionsByPartition:
    """Each sequence's EM log, phone recording, audio, keypoints and masks."""
    versions = {}
    for key in context.instance.get_dynamic_partitions(sequence_partitions.name):
        subject, sequence = split_sequence_key(key)
        versions[key] = observed(roots, roots.raw / subject / sequence, context.log.warning)
    return dg.DataVersionsByPartition(versions)


@dg.observable_source_asset(group_name="raw",
                            partitions_def=sequence_partitions)
def raw_ground_truth(context: dg.OpExecutionContext, roots: CaptureRoots) -> dg.DataVersionsByPartition:
    """Each sequence's studio ground truth (EMDB pickle), "none" where the sequence has none."""
    versions = {}
    for key in context.instance.get_dynamic_partitions(sequence_partitions.name):
        subject, sequence = split_sequence_key(key)
        folder = roots.ground_truth / subject / sequence
        versions[key] = roots.fingerprint(folder) if folder.is_dir() else "none"
    return dg.DataVersionsByPartition(versions)
