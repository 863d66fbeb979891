"""Functional joint centres and bone lengths (:mod:`emdb_core.calibration.joint_centres`): exact on
analytic rigid motion (a ball joint, a hinge), and within their own error model on the bench's
joint-centre movement with the paper's EM errors."""

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.calibration.joint_centres import bone_lengths, pivot_length, sphere_centre
from emdb_core.io.em_log import read_em_log
from emdb_core.synthetic.apriltag_recordings import studio_cameras, write_rig_recording
from emdb_core.synthetic.em_errors import EMHardware
from emdb_core.synthetic.motion import JOINT_CENTRE_MOVEMENT_S
from emdb_core.synthetic.profiles import PROFILES
from emdb_core.synthetic.simulate import SOURCE_V_OFFSET_M
from emdb_core.synthetic.studio_subject import write_calibration
from emdb_core.synthetic.subject import make_subject


def test_a_sphere_and_a_pivot_are_found_exactly():
    """A thigh's sensor 0.25 m below a hip sweeping a patch of its sphere gives the hip's centre; a
    shank's sensor below a knee that only flexes (a hinge: free along its axis, where the shortest
    distance is the true one) gives the femur's length."""
    rng = np.random.default_rng(0)
    hip = np.array([0.1, -0.2, 0.05])
    R_thigh = Rotation.from_euler("xz", rng.uniform(-0.6, 0.6, (300, 2))).as_matrix()
    assert np.allclose(sphere_centre(hip + R_thigh @ np.array([0.03, -0.25, 0.05])), hip, atol=1e-9)
    femur = np.array([0.0, -0.41, 0.0])
    R_shank = R_thigh @ Rotation.from_euler("x", rng.uniform(0.0, 1.4, (300, 1))).as_matrix()
    knee_to_sensor = np.array([0.01, -0.2, 0.04])  # the shank sensor, in the shank's frame
    sensor = hip + R_thigh @ femur + R_shank @ knee_to_sensor
    assert abs(pivot_length(hip, R_shank, sensor) - 0.41) < 1e-9


def test_bone_lengths_on_the_bench_lie_within_their_error_model(tmp_path: Path):
    """The paper profile's EM errors (field distortion, bias, range noise) and the skinned body's own
    sensor frames: every bone's error is within 3.29 σ (99.9 %) of its stated σ, for a man and a
    woman; the errors are measured, not set by the bound (most bones within 1 cm)."""
    noise = PROFILES["paper"]
    cams = studio_cameras(2, 160, 120)
    hardware = EMHardware.draw(noise, np.random.default_rng(3))
    rig = write_rig_recording(tmp_path / "rig", tmp_path / "rig_truth", cams, 1.0, 5.0, noise, hardware,
                              np.random.default_rng(1))
    errors = []
    for k, gender in enumerate(("male", "female")):
        model = BodyModel(gender)
        subject = make_subject("P0", gender, np.random.default_rng([k, 0]), model, noise, SOURCE_V_OFFSET_M)
        folder = tmp_path / gender
        write_calibration(folder, tmp_path / f"{gender}.json", subject, cams, rig, 1.0, 5.0, noise, hardware,
                          np.random.default_rng([k, 1]), JOINT_CENTRE_MOVEMENT_S)
        bones = bone_lengths(read_em_log(folder / "em.parquet"), folder / "em.parquet")
        assert set(bones.names) == {"pelvis", "shoulders", "left_femur", "right_femur", "left_humerus",
                                    "right_humerus"}
        joints = numpy_forward(model, np.zeros((1, 3)), np.zeros((1, 69)), np.zeros((1, 3)), subject.betas)["joints"]
        err = bones.length_m - bones.model_lengths(joints[0])
        assert np.all(np.abs(err) <= 3.29 * bones.sigma_m), dict(zip(bones.names, 1000 * err))
        errors.append(np.abs(err))
    assert np.median(np.concatenate(errors)) < 0.01
