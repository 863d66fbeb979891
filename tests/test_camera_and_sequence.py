"""The camera toolkit (project, unproject, re-rooting) and the SMPL sequence type, against
analytic answers and the body model."""

import numpy as np
import pytest

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import SmplSequence, rest_pelvis
from emdb_core.geometry.camera import intrinsics, pixel_rays, project, reroot, rigid, transform, unproject
from emdb_core.geometry.rotations import aa_to_matrix, random_rotation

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
