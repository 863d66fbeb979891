"""The camera toolkit (project, unproject, re-rooting) and the SMPL sequence type, against
analytic answers and the body model."""

import numpy as np
import pytest

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import SmplSequence, rest_pelvis, world_to_camera
from emdb_core.evaluation.against_reference import (
    evaluate_accuracy,
    evaluate_camera_relative,
    evaluate_fits,
    evaluate_global,
)
from emdb_core.geometry.camera import intrinsics, pixel_rays, project, reroot, rigid, transform, unproject
from emdb_core.geometry.rotations import aa_to_matrix, random_rotation
from emdb_core.io.emdb_pickle import emdb_record

RNG = np.random.default_rng(7)


def test_unproject_inverts_project_and_rays_have_unit_depth():
    K = intrinsics(500.0, 480.0, 320.0, 240.0)
    p_cam = np.c_[RNG.uniform(-1, 1, (50, 2)), RNG.uniform(0.5, 6.0, 50)]
    uv = project(K, p_cam)
    np.testing.assert_allclose(unproject(K, uv[:, 0], uv[:, 1], p_cam[:, 2]), p_cam, atol=1e-12)
    assert np.all(pixel_rays(K, uv[:, 0], uv[:, 1])[:, 2] == 1.0)
    np.testing.assert_allclose(project(K, np.array([0.0, 0.0, 2.0])), [320.0, 240.0])  # the principal point
    np.testing.assert_allclose(project(K, np.array([1.0, -1.0, 2.0])), [570.0, 0.0])  # f x / z + c


def test_transform_applies_each_frames_rigid_motion():
    T = np.stack([rigid(random_rotation(RNG, 3.0), RNG.normal(0, 1, 3)) for _ in range(4)])
    p = RNG.normal(0, 1, (4, 9, 3))
    expect = np.stack([(T[i, :3, :3] @ p[i].T).T + T[i, :3, 3] for i in range(4)])
    np.testing.assert_allclose(transform(T, p), expect, atol=1e-12)


def test_reroot_moves_the_posed_body_rigidly():
    model = BodyModel("male")
    T = 5
    betas = RNG.normal(0, 1, 10)
    root, body, trans = RNG.normal(0, 0.5, (T, 3)), RNG.normal(0, 0.2, (T, 69)), RNG.normal(0, 1, (T, 3))
    R, t = np.stack([random_rotation(RNG, 3.0) for _ in range(T)]), RNG.normal(0, 2, (T, 3))
    root2, trans2 = reroot(R, t, aa_to_matrix(root), trans, rest_pelvis(model, betas))
    a = numpy_forward(model, root, body, trans, betas)["vertices"]
    b = numpy_forward(model, root2, body, trans2, betas)["vertices"]
    np.testing.assert_allclose(b, np.einsum("tij,tnj->tni", R, a) + t[:, None], atol=1e-5)


def test_sequence_round_trips_through_its_arrays_and_checks_shapes():
    T = 6
    seq = SmplSequence(RNG.normal(size=(T, 3)), RNG.normal(size=(T, 69)), RNG.normal(size=(T, 3)), np.zeros(10),
                       "female", "em", {"rec": RNG.random(T)}, {"evaluations": 12.0, "seconds": 3.0})
    back = SmplSequence.from_arrays(seq.arrays())
    assert back.gender == "female" and back.frame == "em" and back.stats == {"evaluations": 12.0}  # no wall clock
    np.testing.assert_array_equal(back.energies["rec"], seq.energies["rec"])
    assert back.objective == pytest.approx(seq.energies["rec"].sum())
    part = seq.select(slice(2, 5))
    assert part.n_frames == 3 and part.energies["rec"].shape == (3,) and part.gender == "female"
    with pytest.raises(ValueError, match="frame must be one of"):
        SmplSequence(seq.poses_root, seq.poses_body, seq.trans, seq.betas, frame="studio")
    with pytest.raises(KeyError, match="gender"):
        SmplSequence.from_arrays({k: v for k, v in seq.arrays().items() if k != "gender"})


def test_evaluating_all_fits_at_once_equals_each_protocol_on_its_own():
    """evaluate_fits poses each body once and moves it into the cameras; the per-protocol functions
    pose the camera-frame parameters: the figures must agree."""
    T = 40
    model = {"female": BodyModel("female")}
    t = np.linspace(0, 2 * np.pi, T)[:, None]
    root, body = 0.3 * np.sin(t + [0.0, 1.0, 2.0]), 0.2 * np.sin(t + np.arange(69))
    trans = np.c_[np.cos(t), 0.9 + 0.0 * t, np.sin(t)]
    betas = RNG.normal(0, 1, 10)
    T_cam = np.stack([rigid(random_rotation(RNG, 0.3), [0.0, 0.0, 3.0]) for _ in range(T)])
    good = np.ones(T, bool)
    good[[3, 17]] = False
    ref = emdb_record("P0_00_test", "female", root, body, trans, betas, intrinsics(300.0, 300.0, 160.0, 120.0),
                      T_cam, 320, 240, np.zeros((T, 24, 2)), good, np.tile([0.0, 0.0, 10.0, 10.0], (T, 1)))
    fit = SmplSequence(root + RNG.normal(0, 0.05, (T, 3)), body + RNG.normal(0, 0.05, (T, 69)),
                       trans + RNG.normal(0, 0.02, (T, 3)), betas, "female", "world")
    T_phone = T_cam @ rigid(random_rotation(RNG, 0.05), RNG.normal(0, 0.02, 3))  # the phone's estimate
    together = evaluate_fits(ref, {"fit": fit}, model.get, T_phone)
    alone = {"accuracy": evaluate_accuracy(ref, fit, model.get),
             "camera": evaluate_camera_relative(ref, world_to_camera(fit, T_phone, model.get), model.get),
             "global": evaluate_global(ref, fit, model.get)}
    for protocol, metrics in alone.items():
        got = together[protocol, "fit"][0]
        for k, v in metrics.per_frame.items():
            np.testing.assert_allclose(got.per_frame[k], v, rtol=1e-4, atol=1e-3, err_msg=f"{protocol} {k}")
        for k, v in metrics.per_sequence.items():
            assert got.per_sequence[k] == pytest.approx(v, rel=1e-4, abs=1e-3), (protocol, k)
    assert together["camera", "fit"][0].per_frame["mpjpe_mm"].mean() > 10  # the perturbation is visible
