"""Shared fixtures: one small simulated capture (paper noise) and its calibration, sync and fits,
materialised once for the whole session."""

from __future__ import annotations

from pathlib import Path

import dagster as dg
import pytest

from emdb_assets.assets.calibration import em_source_offsets, skin_to_sensor_offsets, subject_shape, synced_streams
from emdb_assets.assets.fitting import stage1_fit, stage2_fits, stage2_smoothed
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.partitions import register
from emdb_assets.resources import BodyModelResource, CaptureRoots
from emdb_core.synthetic.simulate import SimConfig, simulate

SMALL = dict(studio_cameras=4, subjects=1, sequences=2, seconds=5.0, width=160, height=120, apriltag_seconds=3.0, studio_fps=10.0,
             calibration_fps=10.0)


STUDIO, MOVING = "seq00_arm_rotations", "seq01_jog_circle"


def run_sim(root: Path, **kw) -> SimConfig:
    cfg = SimConfig(out=root / "raw", gt_out=root / "ground_truth", **{**SMALL, **kw})
    for _ in simulate(cfg):
        pass
    return cfg


@pytest.fixture(scope="session")
def sim(tmp_path_factory) -> SimConfig:
    return run_sim(tmp_path_factory.mktemp("sim"))


@pytest.fixture(scope="session")
def fitted(sim, tmp_path_factory):
    """Calibration, sync and all fitting assets of both sequences materialised; the output root."""
    out = tmp_path_factory.mktemp("fit_outputs")
    instance = dg.DagsterInstance.ephemeral()
    register(instance, sim.out)
    resources = pipeline_resources(CaptureRoots(raw_root=str(sim.out), output_root=str(out)),
                                   BodyModelResource(torch_threads=2))
    assets = [em_source_offsets, subject_shape, skin_to_sensor_offsets, synced_streams, stage1_fit, *stage2_fits,
              stage2_smoothed]
    assert dg.materialize(assets, selection=[em_source_offsets], resources=resources, instance=instance).success
    events = {}
    for seq in (STUDIO, MOVING):
        result = dg.materialize(assets, selection=[subject_shape, skin_to_sensor_offsets, synced_streams, stage1_fit,
                                                   *stage2_fits, stage2_smoothed],
                                partition_key=f"P0_{seq}", resources=resources, instance=instance)
        assert result.success
        events[seq] = {e.asset_key.to_user_string(): e.event_specific_data.materialization.metadata
                       for e in result.get_asset_materialization_events()}
    return out, events
