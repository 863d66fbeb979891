import dagster as dg
import numpy as np
from helpers import picture

from emdb_assets.assets.calibration import em_source_offsets, skin_to_sensor_offsets, subject_shape
from emdb_assets.assets.sync import synced_streams
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.partitions import register
from emdb_assets.resources import CaptureRoots
from emdb_core.io.artefacts import read_arrays
from emdb_core.io.openpose import read_openpose_folder


def test_calibration_and_sync_assets(sim, tmp_path):
    instance = dg.DagsterInstance.ephemeral()
    subjects, sequences = register(instance, sim.out)
    assert subjects == ["P0"] and sequences == ["P0_00_arm_rotations", "P0_01_jog_circle"]
    assert register(instance, sim.out) == ([], [])  # idempotent
    resources = pipeline_resources(CaptureRoots(raw_root=str(sim.out), output_root=str(tmp_path)))
    assets = [em_source_offsets, subject_shape, skin_to_sensor_offsets, synced_streams]
    assert dg.materialize(assets, selection=[em_source_offsets], resources=resources, instance=instance).success
    reused, files = {}, {}
    for key in sequences:  # the subject-level artefacts are computed for the first sequence, reused by the next
        result = dg.materialize(assets, selection=[subject_shape, skin_to_sensor_offsets], partition_key=key,
                                resources=resources, instance=instance)
        assert result.success
        checks = {e.asset_check_key.name: e.passed for e in result.get_asset_check_evaluations()}
        assert checks == {"fits_scan": True, "residuals_plausible": True}
        reused[key] = [e.event_specific_data.materialization.metadata["reused"].value
                       for e in result.get_asset_materialization_events()]
        files[key] = [(tmp_path / "P0" / key[3:] / f).read_bytes() for f in ("subject_shape.npz",
                                                                              "skin_to_sensor_offsets.npz")]
    assert reused == {sequences[0]: [False, False], sequences[1]: [True, True]}
    assert files[sequences[0]] == files[sequences[1]]
    skin = read_arrays(tmp_path / "P0" / "00_arm_rotations" / "skin_to_sensor_offsets.npz")
    assert skin["v"].shape == (12, 3) and np.all(np.linalg.norm(skin["v"], axis=1) < 0.06)
    result = dg.materialize(assets, selection=[synced_streams], partition_key="P0_01_jog_circle",
                            resources=resources, instance=instance)
    assert result.success
    meta = result.get_asset_materialization_events()[0].event_specific_data.materialization.metadata
    assert picture(meta, "clap_alignment").std() > 0
    raw_frames = read_openpose_folder(sim.out / "P0" / "01_jog_circle" / "keypoints", 150)
    assert meta["keypoint_frames_with_several_people"].value == sum(len(people) > 1 for people in raw_frames)
    streams = read_arrays(tmp_path / "P0" / "01_jog_circle" / "synced_streams.npz")
    assert streams["p_em"].shape == (150, 12, 3) and 5.0 < float(streams["clock_offset_s"]) < 50.0
