"""Analytic checks of the fitting building blocks: point-to-triangle distance, closest faces,
alignment, the sparse body forward, the energy terms and the smoothing filter."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from smplx.lbs import batch_rigid_transform, batch_rodrigues

from emdb_core.body.model import BodyModel
from emdb_core.body.posed_subset import KinematicChain
from emdb_core.body.sequence import SmplSequence
from emdb_core.body.skeleton import JOINT
from emdb_core.calibration.shape import e_j, e_s
from emdb_core.fitting import checks
from emdb_core.fitting.point_mesh import ClosestFaces, point_triangle_sq
from emdb_core.fitting.smoothing import smooth_fit
from emdb_core.fitting.stage3.terms import e_dec, e_eik, e_reg, e_rgb
from emdb_core.fitting.terms import e_2d, e_bp, e_rec
from emdb_core.geometry.alignment import apply_similarity, umeyama
from emdb_core.geometry.robust import geman_mcclure
from emdb_core.geometry.rotations import aa_to_matrix, geodesic_deg, random_rotation


@pytest.fixture(scope="module")
def model() -> BodyModel:
    return BodyModel("female")


def test_point_triangle_regions():
    a, b, c = (torch.tensor(x, dtype=torch.float64) for x in ([0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]))
    p = torch.tensor([[0.2, 0.2, 0.5], [2.0, 0.0, 0.0], [0.5, -1.0, 0.0], [-1.0, -1.0, 1.0], [1.0, 1.0, 0.0]],
                     dtype=torch.float64)
    d = point_triangle_sq(p, a.expand_as(p), b.expand_as(p), c.expand_as(p))
    # inside: plane; beyond vertex b; below edge ab; beyond vertex a (diagonal); beyond edge bc
    assert torch.allclose(d, torch.tensor([0.25, 1.0, 1.0, 3.0, 0.5], dtype=torch.float64))


def test_closest_faces_match_trimesh(model):
    rng = np.random.default_rng(0)
    v = model.rest_vertices()
    mesh = trimesh.Trimesh(v, model.faces, process=False)
    n = 60
    pts = mesh.sample(n, seed=1) + rng.normal(0, 0.02, (n, 3))
    faces = ClosestFaces(model.faces, model.num_vertices).select(pts[None], np.array([n]), v[None])[0]
    tri = torch.as_tensor(v[model.faces[faces]])
    ours = point_triangle_sq(torch.as_tensor(pts), tri[:, 0], tri[:, 1], tri[:, 2]).numpy()
    all_tri = mesh.triangles  # brute force: every point against every triangle, by trimesh
    F = len(all_tri)
    closest = trimesh.triangles.closest_point(np.tile(all_tri, (n, 1, 1)), np.repeat(pts, F, axis=0))
    dist = np.linalg.norm(closest - np.repeat(pts, F, axis=0), axis=1).reshape(n, F).min(axis=1)
    assert np.quantile(np.abs(np.sqrt(ours) - dist), 0.99) < 1e-6
    assert np.abs(np.sqrt(ours) - dist).max() < 2e-3  # a rare near-tie picks a face 2 mm off at most


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(5, 30, 3))
    R = random_rotation(rng, np.pi, 5)
    s, t = rng.uniform(0.5, 2.0, 5), rng.normal(size=(5, 3))
    y = apply_similarity(s, R, t, x)
    s2, R2, t2 = umeyama(x, y)
    assert np.allclose(s2, s) and np.allclose(R2, R) and np.allclose(t2, t)
    _, R3, _ = umeyama(x, y, scale=False)
    assert geodesic_deg(R3, R).max() < 1e-4


def test_per_frame_sparse_forward_matches_dense(model):
    rng = np.random.default_rng(3)
    B = 4
    root, body = rng.normal(0, 0.5, (B, 3)), rng.normal(0, 0.3, (B, 69))
    trans, betas = rng.normal(0, 1, (B, 3)), rng.normal(0, 1, 10)
    dense = model(root, body, trans, betas)
    ids = np.stack([rng.choice(model.num_vertices, 50, replace=False) for _ in range(B)])
    sparse = model.forward_sparse(root, body, trans, betas, ids)
    expect = torch.stack([dense.vertices[i, ids[i]] for i in range(B)])
    assert (expect - sparse.vertices).abs().max() < 1e-5
    assert (dense.joints - sparse.joints).abs().max() < 1e-5


def test_kinematic_chain_by_depth_equals_smplx_joint_by_joint():
    """Any tree (parents before children): the depth-batched chain gives smplx's transforms."""
    rng = np.random.default_rng(3)
    parents = torch.tensor([-1] + [int(rng.integers(0, j)) for j in range(1, 30)])
    J_rest = torch.as_tensor(rng.normal(0, 0.3, (30, 3)), dtype=torch.float64)
    rot = batch_rodrigues(torch.as_tensor(rng.normal(0, 0.8, (5 * 30, 3)))).view(5, 30, 3, 3)
    J_posed, A = batch_rigid_transform(rot, J_rest.expand(5, -1, -1), parents, dtype=torch.float64)
    R_global, p_global = KinematicChain(parents, J_rest)(rot)
    assert (R_global - A[..., :3, :3]).abs().max() < 1e-12
    assert (p_global - J_posed).abs().max() < 1e-12


def test_e_rec_counts_valid_sensors_only():
    p = torch.zeros(1, 3, 3)
    R = torch.eye(3).expand(1, 3, 3, 3)
    p_meas = p.clone()
    p_meas[0, 0, 0] = 0.1
    R_meas = R.clone()
    R_meas[0, 1] = torch.as_tensor(aa_to_matrix(np.array([0.0, 0.0, 0.2])), dtype=torch.float32)
    valid = torch.tensor([[True, True, False]])
    p_meas[0, 2] = 5.0  # an invalid sensor's value must not count
    e = e_rec(p, R, p_meas, R_meas, valid)
    assert torch.isclose(e, torch.tensor([0.01 + 8 * np.sin(0.1) ** 2], dtype=torch.float32), rtol=1e-5).all()


def test_e_bp_zero_for_human_poses_and_quadratic_outside():
    from emdb_core.body.joint_ranges import JOINT_RANGES, anatomical_angles, from_anatomical

    body = torch.zeros(3, 69, dtype=torch.float64)
    knee = 3 * (JOINT["left_knee"] - 1)
    body[1, knee] = -0.5  # left knee bent backwards: 0.5 rad against a hyperextension of 10°
    elbow = next(r for r in JOINT_RANGES if r.joint == "left_elbow")
    real = np.radians([140.0, 10.0, 80.0])  # flexed 140°, carrying angle, forearm turned 80°
    body[2, elbow.index:elbow.index + 3] = torch.as_tensor(from_anatomical(real, elbow.axes))
    # its axis-angle lies far outside any box of ±0.6 rad off the hinge axis, yet it is a human pose
    assert np.abs(body[2, elbow.index:elbow.index + 3].numpy()).max() > 1.5
    e = e_bp(body)
    assert e[0] == 0 and e[2] == 0
    assert float(e[1]) == pytest.approx((0.5 - np.radians(10.0)) ** 2, rel=1e-7)  # smplx: angle |v + 1e-8|
    R = aa_to_matrix(body[2, elbow.index:elbow.index + 3].numpy())
    np.testing.assert_allclose(anatomical_angles(R, elbow.axes), real, atol=1e-12)


def test_axis_allowance_covers_the_crosstalk_of_a_misaligned_hinge():
    """A knee flexing 90° about an axis 15° off SMPL's shows about 15° on both off-axis angles,
    which the ranges' allowance takes (``joint_ranges.AXIS_ALLOWANCE_DEG``)."""
    from emdb_core.body.joint_ranges import AXIS_ALLOWANCE_DEG, crosstalk_deg

    angles = crosstalk_deg(90.0, AXIS_ALLOWANCE_DEG)
    assert angles[0] == pytest.approx(90.0, abs=0.5)
    np.testing.assert_allclose(np.abs(angles[1:]), AXIS_ALLOWANCE_DEG, atol=0.5)


def test_e_2d_threshold_and_geman_mcclure():
    x = torch.zeros(1, 25, 2)
    kp = torch.zeros(1, 25, 3)
    kp[0, :, 0] = 3.0
    kp[0, :10, 2] = 0.9  # confident
    kp[0, 10:, 2] = 0.4  # below tau = 0.5: ignored
    e = e_2d(x, kp, 0.5, 5.0, 1.0)
    assert torch.isclose(e, torch.tensor([10 * 25 * 9 / 34]))
    assert geman_mcclure(torch.tensor(1e8), 5.0) < 25.0  # bounded by sigma^2


def test_smoothing_keeps_smooth_motion_and_removes_noise():
    rng = np.random.default_rng(4)
    T = 120
    t = np.arange(T) / 30
    trans = np.stack([t, 0.5 * t ** 2, np.zeros(T)], 1)  # order 2: kept exactly
    root = np.stack([np.zeros(T), 0.8 * t, np.zeros(T)], 1)
    body = np.tile(rng.normal(0, 0.3, 69), (T, 1))
    clean = SmplSequence(root, body, trans, np.zeros(10))
    sm = smooth_fit(clean)
    assert np.abs(sm.trans - trans).max() < 1e-9
    assert geodesic_deg(aa_to_matrix(sm.poses_root), aa_to_matrix(root)).max() < 0.05
    assert (
        geodesic_deg(aa_to_matrix(sm.poses_body.reshape(T, 23, 3)), aa_to_matrix(body.reshape(T, 23, 3))).max() < 1e-5
    )
    noisy = SmplSequence(root, body, trans + rng.normal(0, 0.01, trans.shape), np.zeros(10))
    def residual(f):
        return np.abs(f.trans - trans).mean()

    assert residual(smooth_fit(noisy)) < 0.7 * residual(noisy)
    with pytest.raises(ValueError, match="window"):
        smooth_fit(SmplSequence(root[:5], body[:5], trans[:5], np.zeros(10)))


def _still_fit(T: int = 30, **energies) -> SmplSequence:
    return SmplSequence(np.zeros((T, 3)), np.zeros((T, 69)), np.zeros((T, 3)), np.zeros(10),
                        energies={k: np.asarray(v, float) for k, v in energies.items()})


def test_fit_checks_pass_a_still_fit_and_name_what_diverged():
    T = 30
    assert checks.finite_and_bounded(_still_fit(T, pcl=np.full(T, 1.0)), "stage2").passed
    nan = _still_fit(T)
    nan.poses_body[4, 7] = np.nan
    assert checks.finite_and_bounded(nan, "stage2").figures["finite"] == "False"
    flying = _still_fit(T)
    flying.trans[:, 2] = 0.6 * np.arange(T)  # 18 m/s
    result = checks.finite_and_bounded(flying, "stage2")
    assert not result.passed and result.figures["max_root_step_m"] == pytest.approx(0.6)
    hot = checks.finite_and_bounded(_still_fit(T, rec=np.r_[np.zeros(T - 2), 0.2, 0.05]), "stage1")
    assert not hot.passed and hot.figures["frames_over_bound"] == 1 and hot.figures["max_frame_energy"] == 0.2


def test_joint_limit_check_counts_frames_beyond_the_human_range():
    fit = _still_fit(100)
    knee = 3 * (JOINT["left_knee"] - 1)  # flexion about x, range -10° ... 165°
    low, tol = -np.radians(10.0), checks.JOINT_LIMIT_TOLERANCE_RAD
    fit.poses_body[:2, knee] = low - tol - 0.05  # hyperextended beyond the range by more than the tolerance
    fit.poses_body[2, knee] = low - tol + 0.05  # within the tolerance
    excess = checks.joint_limit_excess_rad(fit.poses_body)
    assert excess[:2, 0] == pytest.approx(tol + 0.05) and excess[2, 0] == pytest.approx(tol - 0.05)
    assert excess[3:].max() == 0
    result = checks.within_joint_limits(fit)
    assert result.passed and result.figures["frames_violating"] == 2 and result.figures["violations_left_knee"] == 2
    assert result.figures["frames"] == "0-1" and result.figures["worst"].startswith("left_knee at frame 0")
    fit.poses_body[5, 3 * (JOINT["right_elbow"] - 1) + 1] = -0.6 - tol  # right elbow bent backwards (range: 15°)
    failed = checks.within_joint_limits(fit)
    assert not failed.passed and failed.figures["frames"] == "0-1, 5"  # 3 of 100 frames > 2.3 %
    assert "3 of 100 frames" in failed.figures["reason"]
    fit.poses_body[7] = np.nan
    assert checks.joint_limit_excess_rad(fit.poses_body)[7].min() == np.inf


def test_depth_check_measures_point_to_body_distance():
    rng = np.random.default_rng(0)
    verts = rng.normal(size=(4, 500, 3))
    pts = np.zeros((4, 50, 3))
    pts[:, :40] = verts[:, :40]
    counts = np.array([40, 40, 0, 40])
    pts[3, :40] = verts[3, :40] + [10.0, 0.0, 0.0]  # a frame whose body left its points
    d = checks.depth_distances_m(verts, pts, counts)
    assert d[0] == d[1] == 0.0 and np.isnan(d[2]) and d[3] > 5.0
    result = checks.near_depth_points(d)
    assert not result.passed and result.figures["frames_with_points"] == 3
    assert result.figures["share_within_bound"] == pytest.approx(2 / 3)
    assert checks.near_depth_points(d[:3]).passed


def test_stage3_terms_on_analytic_cases():
    rgb, target = torch.tensor([[0.2, 0.4, 0.6]]), torch.tensor([[0.0, 0.5, 1.0]])
    assert float(e_rgb(rgb, target)) == pytest.approx((0.2 + 0.1 + 0.4) / 3)
    assert float(e_eik(torch.tensor([[3.0, 4.0, 0.0], [0.0, 1.0, 0.0]]))) == pytest.approx((4.0 ** 2 + 0.0) / 2)
    o, m = torch.tensor([0.5, 0.9]), torch.tensor([1.0, 1.0])
    h = -(0.5 * np.log(0.5) * 2 + 0.9 * np.log(0.9) + 0.1 * np.log(0.1)) / 2
    assert float(e_dec(o, m, 2.0, 0.1)) == pytest.approx(2.0 * -(np.log(0.5) + np.log(0.9)) / 2 + 0.1 * h, rel=1e-6)
    omega, omega_s2 = torch.zeros(2, 75), torch.zeros(2, 75)
    omega[0, 5], omega[1, 73] = 0.1, 0.2  # a body joint; a translation component
    np.testing.assert_allclose(e_reg(omega, omega_s2, 10.0, 1.0).numpy(), [10.0 * 0.01, 1.0 * 0.04], rtol=1e-6)


def test_shape_registration_terms_on_analytic_cases():
    kp, target = torch.zeros(25, 3), torch.zeros(25, 3)
    target[0, 0], target[1, 1] = 0.1, 0.3
    w = torch.ones(25)
    w[1] = 0.0  # not triangulated
    assert float(e_j(kp, target, w)) == pytest.approx(0.01 / 24)
    sigma = 0.01
    inside, outside = torch.tensor([-sigma]), torch.tensor([sigma])
    assert float(e_s(outside, inside, 5.0)) == pytest.approx(0.5 + 0.5)  # ρ(σ)/σ² = 1/2 on either side
    assert float(e_s(inside, outside, 5.0)) == pytest.approx(5 * 0.5 + 5 * 0.5)  # the side to move inside
    assert float(e_s(torch.tensor([1.0]), torch.tensor([0.0]), 5.0)) < 1.0  # bounded for outliers


def test_compiled_e_s1_equals_torch_in_value_and_gradient(model):
    """The numba kernel against the torch E_S1 (float64 autograd) on poses that exercise every
    branch: the T-pose (Rodrigues at zero), large rotations, missing sensors, joints outside
    E_bp's box, nonzero offsets and a translated root."""
    from emdb_core.fitting.inputs import SequenceInputs
    from emdb_core.fitting.stage1 import Stage1Config, Stage1Problem
    from emdb_core.sensors.body_sensors import BodySensors

    rng = np.random.default_rng(3)
    model64 = BodyModel("female").double()
    sensors = BodySensors(model64)
    B, S = 12, len(sensors.names)
    x = rng.normal(0.0, 0.6, (B, 75))
    x[0, :72] = 0.0
    x[1, 3 * JOINT["left_knee"]:3 * JOINT["left_knee"] + 3] = (-0.8, 0.0, 0.0)  # hyperextended
    x[2, 3 * JOINT["right_elbow"]:3 * JOINT["right_elbow"] + 3] = (0.0, -0.8, 0.0)  # bent backwards
    p_em = rng.normal(0.0, 0.5, (B, S, 3))
    R_em = random_rotation(rng, np.pi, B * S).reshape(B, S, 3, 3)
    valid = rng.random((B, S)) > 0.2
    inputs = SequenceInputs("test", "female", rng.normal(0, 1, 10), np.where(valid[..., None], p_em, 0.0),
                            np.where(valid[..., None, None], R_em, 0.0), valid, rng.normal(0, 0.01, (S, 3)),
                            random_rotation(rng, 0.3, S), np.zeros((B, 25, 3)), np.eye(3),
                            np.tile(np.eye(4), (B, 1, 1)), np.zeros((B, 0, 3)), np.zeros(B, dtype=int), (10, 10))
    cfg = Stage1Config(lambda_bp=0.5)  # E_bp's gradient large enough to be seen
    reference = Stage1Problem(sensors, inputs, Stage1Config(lambda_bp=0.5, compiled=False))
    x_t = torch.tensor(x, requires_grad=True)
    terms = reference.energies(x_t)
    (g_ref,) = torch.autograd.grad(sum(terms.values()).sum(), x_t)
    rec, bp, grad = Stage1Problem(sensors, inputs, cfg).energy.terms(x)
    assert bp[1] > 0.1 and bp[2] > 0.05 and bp[0] == 0.0
    # smplx's Rodrigues takes the angle as |v + 1e-8|: relative differences of about 1e-9
    np.testing.assert_allclose(rec, terms["rec"].detach().numpy(), rtol=1e-7)
    np.testing.assert_allclose(bp, terms["bp"].detach().numpy(), rtol=1e-7, atol=1e-15)
    np.testing.assert_allclose(grad, g_ref.numpy(), rtol=1e-6, atol=1e-7 * np.abs(g_ref.numpy()).max())


def test_compiled_e_s2_equals_torch_in_value_and_gradient():
    """The numba E_S2 against the torch one (float64 autograd) on a fast-mode layout, with depth
    points off the triangles' planes and beyond their edges, frames without points, keypoints below
    the confidence threshold, keypoint outliers (Geman-McClure's flat part), missing sensors and
    each ablation (E*_rec or E_prior off)."""
    from emdb_core.body.openpose import BODY25_VERTEX_IDS
    from emdb_core.fitting.inputs import SequenceInputs
    from emdb_core.fitting.point_mesh import sparse_layout
    from emdb_core.fitting.stage2 import SparseBody, Stage2Config, Stage2Problem, ablation
    from emdb_core.sensors.body_sensors import BodySensors

    rng = np.random.default_rng(5)
    model64 = BodyModel("male").double()
    sensors = BodySensors(model64)
    B, S, N = 10, len(sensors.names), 40
    x = np.concatenate([rng.normal(0.0, 0.4, (B, 72)), rng.normal(0.0, 0.2, (B, 3))], axis=1)
    x[0, :72] = 0.0
    x_s1 = x + rng.normal(0.0, 0.1, x.shape)
    s1 = SmplSequence(x_s1[:, :3], x_s1[:, 3:72], x_s1[:, 72:], rng.normal(0, 1, 10), "male", "em")
    betas = s1.betas
    with torch.no_grad():
        out = model64(x[:, :3], x[:, 3:72], x[:, 72:], betas)
        verts = out.vertices.numpy()
    picks = rng.integers(0, verts.shape[1], (B, N))
    points = np.take_along_axis(verts, picks[..., None], 1) + rng.normal(0.0, 0.02, (B, N, 3))
    n_points = rng.integers(5, N + 1, B)
    n_points[3] = 0
    T_cam_world = np.tile(np.eye(4), (B, 1, 1))
    T_cam_world[:, :3, :3] = random_rotation(rng, 0.2, B)
    T_cam_world[:, 2, 3] = 3.0
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X_cam = np.einsum("tij,tnj->tni", T_cam_world[:, :3, :3], verts[:, :25]) + T_cam_world[:, None, :3, 3]
    uv = np.einsum("ij,tnj->tni", K, X_cam)
    keypoints = np.concatenate([uv[..., :2] / uv[..., 2:] + rng.normal(0, 5, (B, 25, 2)), rng.random((B, 25, 1))], -1)
    keypoints[:, :3, :2] += 200.0  # outliers
    keypoints[:, :3, 2] = 0.9
    valid = rng.random((B, S)) > 0.2
    inputs = SequenceInputs("test", "male", betas, rng.normal(0.0, 0.5, (B, S, 3)) * valid[..., None],
                            random_rotation(rng, np.pi, B * S).reshape(B, S, 3, 3) * valid[..., None, None], valid,
                            rng.normal(0, 0.01, (S, 3)), random_rotation(rng, 0.3, S), keypoints, K, T_cam_world,
                            points, n_points, (640, 480))
    for name in ("full", "no_rec", "no_prior"):
        cfg = ablation(Stage2Config(lambda_2d=0.5, lambda_pcl=200.0), name)  # every term's gradient seen
        reference = Stage2Problem(sensors, inputs, s1, ablation(Stage2Config(lambda_2d=0.5, lambda_pcl=200.0,
                                                                             compiled=False), name))
        compiled = Stage2Problem(sensors, inputs, s1, cfg)
        faces = reference.select_faces(slice(0, B), verts)
        x_t = torch.tensor(x, requires_grad=True)
        ids, tri = sparse_layout(model64.faces, faces, np.concatenate([BODY25_VERTEX_IDS, sensors.set.vertex_ids]))
        body = SparseBody(model64.posed_subset(betas, ids), torch.as_tensor(tri))
        terms = reference.energies(slice(0, B), x_t[:, :3], x_t[:, 3:72], x_t[:, 72:], body)
        (g_ref,) = torch.autograd.grad(sum(terms.values()).sum(), x_t)
        ids, tri = sparse_layout(model64.faces, faces, BODY25_VERTEX_IDS)
        values, grad = compiled.energy.terms(np.arange(B), x, ids, tri)
        for k in ("2d", "pcl", "rec_star", "prior"):
            np.testing.assert_allclose(values[k], terms[k].detach().numpy(), rtol=1e-7, atol=1e-12, err_msg=k)
        assert values["pcl"][3] == 0.0 and (values["rec_star"] > 0).all() == (name != "no_rec")
        np.testing.assert_allclose(grad, g_ref.numpy(), rtol=1e-6, atol=1e-7 * np.abs(g_ref.numpy()).max())


def test_e_rec_bound_is_the_error_models_99_9th_percentile():
    """Monte Carlo of the error model: 12 sensors with Gaussian position errors and rotation
    errors per axis (hardware ⊕ skin); the bound holds for 99.9 % of the frames and is not loose
    by more than the union bound's factor."""
    from emdb_core.fitting import error_model as em

    rng = np.random.default_rng(0)
    n, S = 200_000, 12
    sigma_p = np.hypot(em.EM_POSITION_RMS_M, em.SKIN_POSITION_RMS_M) / np.sqrt(3)
    sigma_r = np.radians(np.hypot(em.EM_ANGLE_RMS_DEG, em.SKIN_ANGLE_RMS_DEG)) / np.sqrt(3)
    pos = (rng.normal(0, sigma_p, (n, S, 3)) ** 2).sum((1, 2))
    theta = np.linalg.norm(rng.normal(0, sigma_r, (n, S, 3)), axis=2)
    rot = (8 * np.sin(theta / 2) ** 2).sum(1)  # ‖I - R‖²_F of a rotation by θ
    e = pos + rot
    bound = em.e_rec_bound()
    assert (e > bound).mean() < 1e-3
    assert bound < 1.25 * np.quantile(e, 0.999)
