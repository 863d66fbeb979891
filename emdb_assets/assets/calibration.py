"""Calibration assets: the rig's source offset (once), the shape and skin-to-sensor offsets of each
sequence's subject (computed once per subject, see :mod:`emdb_assets.partitions`), and each
sequence's synced streams. Artefacts are ``.npz`` files stored by the array IO manager
(:mod:`emdb_assets.io_managers`); the subject-level results are computed once per subject into a
content-addressed cache (``P{k}/cache/``) and stored for each of the subject's sequences."""

import hashlib
import json

import dagster as dg
import numpy as np

from emdb_assets.assets.sources import (body_model_files, raw_rig_recording, raw_sequence, raw_subject_studio,
                                        subject_fingerprint)
from emdb_assets.artefacts import EAGER, input_aware_version
from emdb_assets.io_managers import FOLDER_KEY
from emdb_assets.metadata import markdown_table, png_md
from emdb_assets.partitions import sequence_partitions
from emdb_assets.resources import BodyModelResource, CaptureRoots
from emdb_core.calibration.body_calibration import calibrate_skin_offsets
from emdb_core.calibration.rig import calibrate_rig
from emdb_core.calibration.shape import register_shape, triangulate_keypoints
from emdb_core.calibration.source_offsets import SourceOffsets
from emdb_core.ingest.fingerprint import folder_fingerprint
from emdb_core.ingest.naming import split_sequence_key
from emdb_core.io.artefacts import arrays_digest, cached_arrays
from emdb_core.io.openpose import frame_name, read_openpose_frame
from emdb_core.io.studio import read_mesh, read_studio_cameras
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.render.plots import twin_plot_png
from emdb_core.sync.streams import SyncedStreams, clap_signals, sync_sequence


@dg.asset(group_name="calibration", code_version="1", deps=[raw_rig_recording], automation_condition=EAGER,
          metadata={FOLDER_KEY: "rig"},
          check_specs=[dg.AssetCheckSpec("residuals_plausible", asset="em_source_offsets", blocking=True)])
def em_source_offsets(context: dg.AssetExecutionContext, roots: CaptureRoots):
    """O_0 (source tag -> EM origin) and the tag offsets O_s from the rig's Apriltag recording."""
    def progress(i: int, n: int) -> None:
        if i % 25 == 0 or i == n:
            context.log.info(f"tracking tags: frame {i}/{n}")

    offsets, track = calibrate_rig(roots.raw / "rig" / "apriltag_recording", progress)
    ok = offsets.pos_median_m < 0.03 and offsets.rot_median_deg < 10 and offsets.n_obs >= 100
    return dg.MaterializeResult(
        value=offsets,
        metadata={"observations": offsets.n_obs,
                  "median_position_residual_mm": 1000 * offsets.pos_median_m,
                  "median_rotation_residual_deg": offsets.rot_median_deg,
                  "tags_seen_fraction": float(track.seen().mean()),
                  "t_source_mm": markdown_table(["x", "y", "z"], [list(1000 * offsets.t_source)])},
        check_results=[dg.AssetCheckResult(check_name="residuals_plausible", passed=bool(ok), metadata={
            "median_position_residual_mm": 1000 * offsets.pos_median_m, "observations": offsets.n_obs})])


SHAPE_VERSION = "2"  # 2: smplx joints in E_J
OFFSETS_VERSION = "1"


def cache_key(*parts: str) -> str:
    """One fingerprint of everything a subject-level artefact is computed from."""
    return hashlib.sha256("|".join(parts).encode()).hexdigest()


@dg.asset(group_name="calibration", code_version=SHAPE_VERSION, partitions_def=sequence_partitions,
          deps=[raw_subject_studio, body_model_files], automation_condition=EAGER,
          check_specs=[dg.AssetCheckSpec("fits_scan", asset="subject_shape", blocking=True)])
def subject_shape(context: dg.AssetExecutionContext, roots: CaptureRoots, body_model: BodyModelResource):
    """β of the sequence's subject, registered to the A-pose scan (3D keypoints, then the two-sided
    surface term). Computed once per subject (``P{k}/cache/subject_shape.npz``, keyed by the
    subject's raw fingerprint, the code version and the body model); its other sequences reuse it."""
    subject, _ = split_sequence_key(context.partition_key)
    studio = roots.raw / subject / "studio"
    gender = json.loads((roots.raw / subject / "subject.json").read_text())["gender"]
    model = body_model.load(gender)

    def compute() -> dict[str, np.ndarray]:
        context.log.info(f"registering the shape of {subject}")
        cams = read_studio_cameras(studio / "cameras.json")
        kp3d = triangulate_keypoints(cams, [read_openpose_frame(studio / "scan_keypoints" / c.name / frame_name(0))[0]
                                            for c in cams])
        scan = read_mesh(studio / "scan.ply")
        fit = register_shape(model, np.asarray(scan.vertices), np.asarray(scan.vertex_normals), kp3d, log=context.log.info)
        return {"betas": fit.betas, "gender": np.asarray(gender), "poses_root": fit.poses_root,
                "poses_body": fit.poses_body, "trans": fit.trans,
                "residuals_m": np.array([fit.keypoint_rms_m, fit.scan_to_model_m, fit.model_to_scan_m]),
                "keypoints_used": np.asarray(fit.n_keypoints)}

    raw = subject_fingerprint(roots, subject)
    key = cache_key("subject_shape", SHAPE_VERSION, raw, model.sha256)
    a, reused = cached_arrays(roots.outputs / subject / "cache" / "subject_shape.npz", key, compute)
    kp_rms, scan_to_model, model_to_scan = (float(x) for x in a["residuals_m"])
    # bounds from the capture bench: a detector's keypoints sit 3-5 cm off SMPL's joints, and 10 betas
    # leave about 1 cm of a real person's surface unexplained
    ok = model_to_scan < 0.02 and kp_rms < 0.06
    return dg.MaterializeResult(
        value=a, data_version=input_aware_version(context, raw),
        metadata={"subject": subject, "reused": reused, "gender": gender,
                  "betas": markdown_table([f"b{i}" for i in range(10)], [list(a["betas"])]),
                  "keypoint_rms_mm": 1000 * kp_rms, "scan_to_model_mm": 1000 * scan_to_model,
                  "model_to_scan_mm": 1000 * model_to_scan, "keypoints_used": int(a["keypoints_used"])},
        check_results=[dg.AssetCheckResult(check_name="fits_scan", passed=bool(ok),
                                           metadata={"model_to_scan_mm": 1000 * model_to_scan})])


@dg.asset(group_name="calibration", code_version=OFFSETS_VERSION, partitions_def=sequence_partitions,
          deps=[raw_subject_studio, body_model_files], automation_condition=EAGER,
          check_specs=[dg.AssetCheckSpec("residuals_plausible", asset="skin_to_sensor_offsets", blocking=True)])
def skin_to_sensor_offsets(context: dg.AssetExecutionContext, roots: CaptureRoots, body_model: BodyModelResource,
                           subject_shape: dict, em_source_offsets: SourceOffsets):
    """(v_s, Q_s) of the 12 sensors of the sequence's subject from the 3 s calibration sequence;
    computed once per subject (``P{k}/cache/skin_to_sensor_offsets.npz``), like :func:`subject_shape`."""
    subject, _ = split_sequence_key(context.partition_key)
    shape, rig = subject_shape, em_source_offsets
    model = body_model.load(str(shape["gender"]))

    def compute() -> dict[str, np.ndarray]:
        context.log.info(f"calibrating the skin-to-sensor offsets of {subject}")
        skin = calibrate_skin_offsets(roots.raw / subject / "calibration", roots.raw / subject / "studio" / "cameras.json",
                                      BodySensors(model), shape["betas"], rig)
        return {"v": skin.v, "Q": skin.Q, "sensor_names": np.asarray(skin.sensor_names), "pos_rms_m": skin.pos_rms_m,
                "rot_rms_deg": skin.rot_rms_deg, "n_frames": np.asarray(skin.n_frames)}

    raw = subject_fingerprint(roots, subject)
    key = cache_key("skin_to_sensor_offsets", OFFSETS_VERSION, raw, arrays_digest(shape), arrays_digest(rig.arrays()),
                    model.sha256)
    a, reused = cached_arrays(roots.outputs / subject / "cache" / "skin_to_sensor_offsets.npz", key, compute)
    ok = float(np.median(a["pos_rms_m"])) < 0.03 and bool(np.all(a["n_frames"] >= 3))
    rows = [[str(n), 1000 * float(np.linalg.norm(v)), 1000 * float(r), float(d), int(k)]
            for n, v, r, d, k in zip(a["sensor_names"], a["v"], a["pos_rms_m"], a["rot_rms_deg"], a["n_frames"])]
    return dg.MaterializeResult(
        value=a, data_version=input_aware_version(context, raw),
        metadata={"subject": subject, "reused": reused, "offsets": markdown_table(["sensor", "|v| mm", "pos residual mm", "rot residual deg", "frames"], rows)},
        check_results=[dg.AssetCheckResult(check_name="residuals_plausible", passed=ok, metadata={
            "median_position_residual_mm": 1000 * float(np.median(a["pos_rms_m"]))})])


def clap_png(streams: SyncedStreams) -> bytes:
    """The audio envelope and the EM kink score around the clap on the phone clock."""
    (t_audio, audio), (t_em, em) = clap_signals(streams)
    return twin_plot_png((t_audio, audio, "audio envelope"), (t_em, em, "EM wrist kink score"),
                         "clap, EM shifted by the clock offset", "phone clock [s]", "audio envelope", "EM kink score")


@dg.asset(group_name="sync", code_version="1", partitions_def=sequence_partitions, deps=[raw_sequence],
          automation_condition=EAGER,
          check_specs=[dg.AssetCheckSpec("clap_and_packets", asset="synced_streams", blocking=True)])
def synced_streams(context: dg.AssetExecutionContext, roots: CaptureRoots):
    """EM->phone clock offset from the clap and the EM resampled to the video frames."""
    subject, sequence = split_sequence_key(context.partition_key)
    raw = roots.raw / subject / sequence
    streams = sync_sequence(raw)
    missing = streams.em.missing_fraction
    ok = streams.sync.confidence >= 15 and missing < 0.2
    return dg.MaterializeResult(
        value=streams, data_version=input_aware_version(context, folder_fingerprint(raw)),
        metadata={"clock_offset_s": streams.sync.offset_s,
                  "clap_audio_s": streams.sync.audio.time_s, "clap_em_s": streams.sync.em.time_s,
                  "clap_confidence": streams.sync.confidence, "missing_fraction": missing,
                  "keypoint_frames_with_several_people": streams.keypoints.choices,
                  "keypoint_frames_without_detection": streams.keypoints.empty,
                  "frames": len(streams.em.frame_times_s),
                  "clap_alignment": png_md(clap_png(streams), "clap")},
        check_results=[dg.AssetCheckResult(check_name="clap_and_packets", passed=bool(ok), metadata={
            "clap_confidence": streams.sync.confidence, "missing_fraction": missing})])
