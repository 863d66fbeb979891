"""Stage 1 on real-speed motion: a jog in the AMASS layout (a woman, the project's example file),
simulated and calibrated through the assets, fitted in both modes."""

from __future__ import annotations

import dagster as dg
import numpy as np
import pytest
from helpers import run_sim

from emdb_assets.assets.calibration import em_source_offsets, skin_to_sensor_offsets, subject_shape
from emdb_assets.assets.sync import synced_streams
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.partitions import register
from emdb_assets.resources import CaptureRoots
from emdb_core.body.joint_ranges import JOINT_RANGES, anatomical_angles
from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.evaluation import metrics as M
from emdb_core.fitting import checks
from emdb_core.fitting.inputs import load_sequence_inputs
from emdb_core.fitting.stage1 import Stage1Config, fit_stage1
from emdb_core.geometry.rotations import aa_to_matrix
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.synthetic.recorded_motion import write_example_amass

# A frame left in a wrong basin (a limb folded or turned the other way) is 50-100 mm off; in the
# right basin stage 1 stays at its noise level, 15-30 mm MPJPE-PA on this bench.
WRONG_BASIN_MM = 40.0


@pytest.fixture(scope="module")
def jog(tmp_path_factory):
    """The jog's capture (4 s of jogging after the preamble), its stage 1 inputs and its truth."""
    root = tmp_path_factory.mktemp("jog")
    motion = write_example_amass(root / "motions" / "example_jog_circle.npz", "jog_circle", 4.0, "female",
                                 betas=np.random.default_rng(0).normal(0, 1, 10).clip(-2.5, 2.5))
    sim = run_sim(root, motions=[motion], studio_sequences=1, width=160, height=120)
    instance = dg.DagsterInstance.ephemeral()
    register(instance, sim.out)
    out = root / "outputs"
    resources = pipeline_resources(CaptureRoots(raw_root=str(sim.out), output_root=str(out)))
    assets = [em_source_offsets, subject_shape, skin_to_sensor_offsets, synced_streams]
    assert dg.materialize(assets, selection=assets[:1], resources=resources, instance=instance).success
    seq = "00_example_jog_circle"
    assert dg.materialize(assets, selection=assets[1:], partition_key=f"P0_{seq}", resources=resources,
                          instance=instance).success
    art = out / "P0" / seq
    inputs = load_sequence_inputs(sim.out / "P0" / seq, art / "synced_streams.npz", art / "subject_shape.npz",
                                  art / "skin_to_sensor_offsets.npz")
    return inputs, read_emdb_pickle(sim.gt_out / "P0" / seq / f"P0_{seq}_data.pkl")["smpl"]


@pytest.mark.parametrize("mode", ["fast", "paper"])
def test_stage1_holds_on_a_recorded_jog(jog, mode):
    """Every frame within stage 1's energy bound and the joint ranges; every frame with all 12
    sensors received within :data:`WRONG_BASIN_MM` of the truth. The truth does jog: knees flexed
    past 90°. (Before each sensor's skin patch was kept on its own segment, 84 of the 183 frames
    ended at E_rec up to 7, 50-100 mm off.)"""
    inputs, truth = jog
    knee = next(r for r in JOINT_RANGES if r.joint == "left_knee")
    flexion = np.degrees(np.abs(anatomical_angles(aa_to_matrix(truth["poses_body"][:, knee.index:knee.index + 3]),
                                                  knee.axes)[:, 0]))
    assert flexion.max() > 90
    sensors = BodySensors(BodyModel("female"))
    fit = fit_stage1(sensors, inputs, Stage1Config(mode=mode))
    bounded = checks.finite_and_bounded(fit, "stage1")
    assert bounded.passed and checks.within_joint_limits(fit).passed, bounded.figures["reason"]
    g = numpy_forward(sensors.model, truth["poses_root"], truth["poses_body"], truth["trans"], truth["betas"])
    p = numpy_forward(sensors.model, fit.poses_root, fit.poses_body, fit.trans, fit.betas)
    error_mm = M.mpjpe_pa_mm(p["joints"], g["joints"])
    every_sensor = inputs.valid.all(axis=1)
    assert every_sensor.sum() > 0.7 * fit.n_frames
    assert error_mm[every_sensor].max() < WRONG_BASIN_MM, np.flatnonzero(every_sensor & (error_mm >= WRONG_BASIN_MM))
