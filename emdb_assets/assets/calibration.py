"""Calibration assets: the rig's source offset (once), each subject's shape and skin-to-sensor
offsets, and each sequence's synced streams. Artefacts are ``.npz`` files under the output root."""

import json

import dagster as dg
import numpy as np

from emdb_assets.assets.sources import raw_rig_recording, raw_sequence, raw_subject_studio
from emdb_assets.artefacts import png_md
from emdb_assets.metadata import markdown_table
from emdb_assets.partitions import sequence_partitions, split_sequence_key, subject_partitions
from emdb_assets.resources import BodyModelResource, CaptureRoots
from emdb_core.atomic import atomic_savez
from emdb_core.calibration.body_calibration import calibrate_skin_offsets
from emdb_core.calibration.rig import calibrate_rig
from emdb_core.calibration.shape import register_shape, triangulate_keypoints
from emdb_core.calibration.source_offsets import SourceOffsets
from emdb_core.io.openpose import frame_name, read_openpose_frame
from emdb_core.io.studio import read_mesh, read_studio_cameras
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.sync.streams import clap_plot_png, sync_sequence


def _load(path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@dg.asset(group_name="calibration", code_version="1", deps=[raw_rig_recording],
          check_specs=[dg.AssetCheckSpec("residuals_plausible", asset="em_source_offsets", blocking=True)])
def em_source_offsets(context: dg.AssetExecutionContext, roots: CaptureRoots) -> dg.MaterializeResult:
    """O_0 (source tag -> EM origin) and the tag offsets O_s from the rig's Apriltag recording."""
    def progress(i: int, n: int) -> None:
        if i % 25 == 0 or i == n:
            context.log.info(f"tracking tags: frame {i}/{n}")

    offsets, track = calibrate_rig(roots.raw / "rig" / "apriltag_recording", progress)
    out = roots.outputs / "rig" / "em_source_offsets.npz"
    atomic_savez(out, **offsets.arrays())
    ok = offsets.pos_median_m < 0.03 and offsets.rot_median_deg < 10 and offsets.n_obs >= 100
    return dg.MaterializeResult(
        metadata={"path": dg.MetadataValue.path(str(out)), "observations": offsets.n_obs,
                  "median_position_residual_mm": 1000 * offsets.pos_median_m,
                  "median_rotation_residual_deg": offsets.rot_median_deg,
                  "tags_seen_fraction": float(track.seen().mean()),
                  "t_source_mm": markdown_table(["x", "y", "z"], [list(1000 * offsets.t_source)])},
        check_results=[dg.AssetCheckResult(check_name="residuals_plausible", passed=bool(ok), metadata={
            "median_position_residual_mm": 1000 * offsets.pos_median_m, "observations": offsets.n_obs})])


@dg.asset(group_name="calibration", code_version="1", partitions_def=subject_partitions, deps=[raw_subject_studio],
          check_specs=[dg.AssetCheckSpec("fits_scan", asset="subject_shape", blocking=True)])
def subject_shape(context: dg.AssetExecutionContext, roots: CaptureRoots,
                  body_model: BodyModelResource) -> dg.MaterializeResult:
    """β registered to the subject's A-pose scan (3D keypoints, then the two-sided surface term)."""
    subject = context.partition_key
    studio = roots.raw / subject / "studio"
    gender = json.loads((roots.raw / subject / "subject.json").read_text())["gender"]
    cams = read_studio_cameras(studio / "cameras.json")
    kp3d = triangulate_keypoints(cams, [read_openpose_frame(studio / "scan_keypoints" / c.name / frame_name(0))[0]
                                        for c in cams])
    scan = read_mesh(studio / "scan.ply")
    fit = register_shape(body_model.load(gender), np.asarray(scan.vertices), np.asarray(scan.vertex_normals), kp3d)
    out = roots.outputs / subject / "subject_shape.npz"
    atomic_savez(out, betas=fit.betas, gender=np.asarray(gender), poses_root=fit.poses_root, poses_body=fit.poses_body,
                 trans=fit.trans)
    ok = fit.model_to_scan_m < 0.01 and fit.keypoint_rms_m < 0.03
    return dg.MaterializeResult(
        metadata={"path": dg.MetadataValue.path(str(out)), "gender": gender,
                  "betas": markdown_table([f"b{i}" for i in range(10)], [list(fit.betas)]),
                  "keypoint_rms_mm": 1000 * fit.keypoint_rms_m, "scan_to_model_mm": 1000 * fit.scan_to_model_m,
                  "model_to_scan_mm": 1000 * fit.model_to_scan_m, "keypoints_used": fit.n_keypoints},
        check_results=[dg.AssetCheckResult(check_name="fits_scan", passed=bool(ok),
                                           metadata={"model_to_scan_mm": 1000 * fit.model_to_scan_m})])


@dg.asset(group_name="calibration", code_version="1", partitions_def=subject_partitions,
          deps=[em_source_offsets, subject_shape, raw_subject_studio],
          check_specs=[dg.AssetCheckSpec("residuals_plausible", asset="skin_to_sensor_offsets", blocking=True)])
def skin_to_sensor_offsets(context: dg.AssetExecutionContext, roots: CaptureRoots,
                           body_model: BodyModelResource) -> dg.MaterializeResult:
    """(v_s, Q_s) of the 12 sensors from the 3 s calibration sequence."""
    subject = context.partition_key
    shape = _load(roots.outputs / subject / "subject_shape.npz")
    rig = SourceOffsets.from_arrays(_load(roots.outputs / "rig" / "em_source_offsets.npz"))
    sensors = BodySensors(body_model.load(str(shape["gender"])))
    skin = calibrate_skin_offsets(roots.raw / subject / "calibration", roots.raw / subject / "studio" / "cameras.json",
                                  sensors, shape["betas"], rig)
    out = roots.outputs / subject / "skin_to_sensor_offsets.npz"
    atomic_savez(out, v=skin.v, Q=skin.Q, sensor_names=np.asarray(skin.sensor_names), pos_rms_m=skin.pos_rms_m,
                 rot_rms_deg=skin.rot_rms_deg)
    ok = float(np.median(skin.pos_rms_m)) < 0.03 and bool(np.all(skin.n_frames >= 3))
    rows = [[n, 1000 * float(np.linalg.norm(v)), 1000 * float(r), float(a), int(k)]
            for n, v, r, a, k in zip(skin.sensor_names, skin.v, skin.pos_rms_m, skin.rot_rms_deg, skin.n_frames)]
    return dg.MaterializeResult(
        metadata={"path": dg.MetadataValue.path(str(out)),
                  "offsets": markdown_table(["sensor", "|v| mm", "pos residual mm", "rot residual deg", "frames"], rows)},
        check_results=[dg.AssetCheckResult(check_name="residuals_plausible", passed=ok, metadata={
            "median_position_residual_mm": 1000 * float(np.median(skin.pos_rms_m))})])


@dg.asset(group_name="sync", code_version="1", partitions_def=sequence_partitions, deps=[raw_sequence],
          check_specs=[dg.AssetCheckSpec("clap_and_packets", asset="synced_streams", blocking=True)])
def synced_streams(context: dg.AssetExecutionContext, roots: CaptureRoots) -> dg.MaterializeResult:
    """EM->phone clock offset from the clap and the EM resampled to the video frames."""
    subject, sequence = split_sequence_key(context.partition_key)
    streams = sync_sequence(roots.raw / subject / sequence)
    out = roots.outputs / subject / sequence / "synced_streams.npz"
    atomic_savez(out, **streams.arrays())
    missing = streams.em.missing_fraction
    ok = streams.sync.confidence >= 15 and missing < 0.2
    return dg.MaterializeResult(
        metadata={"path": dg.MetadataValue.path(str(out)), "clock_offset_s": streams.sync.offset_s,
                  "clap_audio_s": streams.sync.audio.time_s, "clap_em_s": streams.sync.em.time_s,
                  "clap_confidence": streams.sync.confidence, "missing_fraction": missing,
                  "keypoint_frames_with_several_people": streams.keypoints.choices,
                  "keypoint_frames_without_detection": streams.keypoints.empty,
                  "frames": len(streams.em.frame_times_s),
                  "clap_alignment": png_md(clap_plot_png(streams), "clap")},
        check_results=[dg.AssetCheckResult(check_name="clap_and_packets", passed=bool(ok), metadata={
            "clap_confidence": streams.sync.confidence, "missing_fraction": missing})])
