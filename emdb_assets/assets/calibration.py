"""Calibration assets: the rig's source offset (once), and the shape and skin-to-sensor offsets of
each sequence's subject (computed once per subject, see :mod:`emdb_assets.partitions`). Artefacts
are ``.npz`` files stored by the array IO manager (:mod:`emdb_assets.io_managers`); the
subject-level results are computed once per subject into a content-addressed cache
(``P{k}/cache/``) and stored for each of the subject's sequences."""

import hashlib
import json

import dagster as dg
import numpy as np
import pandas as pd

from emdb_assets.assets.raw import (
    body_model_files,
    raw_rig_recording,
    raw_subject_studio,
    subject_fingerprint,
)
from emdb_assets.automation import FOLLOWS_INPUTS
from emdb_assets.data_versions import input_aware_version
from emdb_assets.fit_checks import check_outputs, failure_lines
from emdb_assets.io_managers import FOLDER_KEY
from emdb_assets.metadata import table
from emdb_assets.partitions import sequence_partitions
from emdb_assets.resources import BodyModelResource, CaptureRoots
from emdb_assets.settings import SETTINGS
from emdb_core.calibration.body_calibration import calibrate_skin_offsets
from emdb_core.calibration.rig import calibrate_rig
from emdb_core.calibration.shape import SubjectShape, register_shape, scan_fit_check, triangulate_keypoints
from emdb_core.calibration.skin_offsets import SkinOffsets
from emdb_core.calibration.source_offsets import SourceOffsets
from emdb_core.fitting.checks import Check
from emdb_core.ingest import layout
from emdb_core.ingest.layout import split_sequence_key
from emdb_core.io.artefacts import arrays_digest, cached_arrays
from emdb_core.io.openpose import frame_name, read_openpose_frame
from emdb_core.io.studio import read_mesh, read_studio_cameras
from emdb_core.sensors.body_sensors import BodySensors


@dg.asset(group_name="calibration", code_version="1", deps=[raw_rig_recording], automation_condition=FOLLOWS_INPUTS,
          metadata={FOLDER_KEY: "rig"},
          check_specs=[dg.AssetCheckSpec("residuals_plausible", asset="em_source_offsets", blocking=True)])
def em_source_offsets(context: dg.AssetExecutionContext, roots: CaptureRoots):
    """O_0 (source tag -> EM origin) and the tag offsets O_s from the rig's Apriltag recording."""
    def progress(i: int, n: int) -> None:
        if i % 25 == 0 or i == n:
            context.log.info(f"tracking tags: frame {i}/{n}")

    offsets, track = calibrate_rig(roots.raw / layout.RIG_DIR / layout.APRILTAG_RECORDING_DIR, progress)
    ok = (offsets.pos_median_m < EM_RESIDUAL_POSITION_M and offsets.rot_median_deg < EM_RESIDUAL_ROTATION_DEG
          and offsets.n_obs >= MIN_RIG_OBSERVATIONS)
    return dg.MaterializeResult(
        value=offsets,
        metadata={"observations": offsets.n_obs,
                  "median_position_residual_mm": 1000 * offsets.pos_median_m,
                  "median_rotation_residual_deg": offsets.rot_median_deg,
                  "tags_seen_fraction": float(track.seen().mean()),
                  "t_source_mm": table(pd.DataFrame([1000 * offsets.t_source], columns=["x", "y", "z"]))},
        check_results=[dg.AssetCheckResult(check_name="residuals_plausible", passed=bool(ok), metadata={
            "median_position_residual_mm": 1000 * offsets.pos_median_m, "observations": offsets.n_obs})])


SHAPE_VERSION = SETTINGS.versioned("4", "device")  # an optimisation: another device ends it elsewhere
# Residual bounds of the EM calibrations (docs/checks.md): 3 SD of the EM sensors' own error (the paper:
# 1 cm and 2-3°), which the Apriltag tracking (millimetres) does not add to; enough observations for the
# medians to mean something.
EM_RESIDUAL_POSITION_M = 3 * 0.01
EM_RESIDUAL_ROTATION_DEG = 3 * 3.0
MIN_RIG_OBSERVATIONS = 100
MIN_CALIBRATION_FRAMES = 3
OFFSETS_VERSION = "1"


def cache_key(*parts: str) -> str:
    """One fingerprint of everything a subject-level artefact is computed from."""
    return hashlib.sha256("|".join(parts).encode()).hexdigest()


@dg.asset(group_name="calibration", code_version=SHAPE_VERSION, partitions_def=sequence_partitions,
          deps=[raw_subject_studio, body_model_files], automation_condition=FOLLOWS_INPUTS,
          check_specs=[dg.AssetCheckSpec("fits_scan", asset="subject_shape", blocking=True,
                                         partitions_def=sequence_partitions)])
def subject_shape(context: dg.AssetExecutionContext, roots: CaptureRoots, body_model: BodyModelResource):
    """β of the sequence's subject, registered to the A-pose scan (3D keypoints, then the two-sided
    surface term). Computed once per subject (``P{k}/cache/subject_shape.npz``, keyed by the
    subject's raw fingerprint, the code version and the body model); its other sequences reuse it."""
    subject, _ = split_sequence_key(context.partition_key)
    studio = roots.raw / subject / layout.STUDIO_DIR
    gender = json.loads((roots.raw / subject / layout.SUBJECT_JSON).read_text())["gender"]
    model = body_model.load(gender)

    def compute() -> dict[str, np.ndarray]:
        context.log.info(f"registering the shape of {subject}")
        cams = read_studio_cameras(studio / layout.CAMERAS_JSON)
        kp3d = triangulate_keypoints(
            cams, [read_openpose_frame(studio / layout.SCAN_KEYPOINTS_DIR / c.name / frame_name(0))[0] for c in cams]
        )
        scan = read_mesh(studio / layout.SCAN_PLY)
        fit = register_shape(
            model, np.asarray(scan.vertices), np.asarray(scan.vertex_normals), kp3d, log=context.log.info
        )
        return fit.arrays()

    raw = subject_fingerprint(roots, subject)
    key = cache_key("subject_shape", SHAPE_VERSION, raw, model.sha256)
    a, reused = cached_arrays(roots.outputs / subject / "cache" / "subject_shape.npz", key, compute)
    shape = SubjectShape.from_arrays(a)
    key = context.partition_key
    checks = {"fits_scan": Check(*scan_fit_check(shape))}
    results, failed = check_outputs("subject_shape", checks, lambda check: roots.accepts(key, "subject_shape", check))
    for line in failure_lines("subject_shape", key, checks):
        context.log.error(line)
    return dg.MaterializeResult(
        value=shape, data_version=input_aware_version(context, raw),
        metadata={"subject": subject, "reused": reused, "gender": gender,
                  "betas": table(pd.DataFrame([shape.betas], columns=[f"b{i}" for i in range(len(shape.betas))])),
                  "keypoint_rms_mm": 1000 * shape.keypoint_rms_m, "scan_to_model_mm": 1000 * shape.scan_to_model_m,
                  "model_to_scan_mm": 1000 * shape.model_to_scan_m, "keypoints_used": shape.keypoints_used,
                  **failed},
        check_results=results)


@dg.asset(group_name="calibration", code_version=OFFSETS_VERSION, partitions_def=sequence_partitions,
          deps=[raw_subject_studio, body_model_files], automation_condition=FOLLOWS_INPUTS,
          check_specs=[dg.AssetCheckSpec("residuals_plausible", asset="skin_to_sensor_offsets", blocking=True,
                                         partitions_def=sequence_partitions)])
def skin_to_sensor_offsets(context: dg.AssetExecutionContext, roots: CaptureRoots, body_model: BodyModelResource,
                           subject_shape: SubjectShape, em_source_offsets: SourceOffsets):
    """(v_s, Q_s) of the 12 sensors of the sequence's subject from the 3 s calibration sequence;
    computed once per subject (``P{k}/cache/skin_to_sensor_offsets.npz``), like :func:`subject_shape`."""
    subject, _ = split_sequence_key(context.partition_key)
    shape, rig = subject_shape, em_source_offsets
    model = body_model.load(shape.gender)

    def compute() -> dict[str, np.ndarray]:
        context.log.info(f"calibrating the skin-to-sensor offsets of {subject}")
        skin = calibrate_skin_offsets(
            roots.raw / subject / layout.CALIBRATION_DIR,
            roots.raw / subject / layout.STUDIO_DIR / layout.CAMERAS_JSON,
            BodySensors(model),
            shape.betas,
            rig,
        )
        return skin.arrays()

    raw = subject_fingerprint(roots, subject)
    key = cache_key("skin_to_sensor_offsets", OFFSETS_VERSION, raw, arrays_digest(shape.arrays()),
                    arrays_digest(rig.arrays()), model.sha256)
    a, reused = cached_arrays(roots.outputs / subject / "cache" / "skin_to_sensor_offsets.npz", key, compute)
    skin = SkinOffsets.from_arrays(a)
    ok = (float(np.median(skin.pos_rms_m)) < EM_RESIDUAL_POSITION_M
          and bool(np.all(skin.n_frames >= MIN_CALIBRATION_FRAMES)))
    offsets = pd.DataFrame({"sensor": skin.sensor_names, "|v| mm": 1000 * np.linalg.norm(skin.v, axis=1),
                            "pos residual mm": 1000 * skin.pos_rms_m, "rot residual deg": skin.rot_rms_deg,
                            "frames": skin.n_frames})
    return dg.MaterializeResult(
        value=skin,
        data_version=input_aware_version(context, raw),
        metadata={
            "subject": subject,
            "reused": reused,
            "offsets": table(offsets),
        },
        check_results=[
            dg.AssetCheckResult(
                check_name="residuals_plausible",
                passed=ok,
                metadata={"median_position_residual_mm": 1000 * float(np.median(skin.pos_rms_m))},
            )
        ],
    )
