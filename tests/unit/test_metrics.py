"""Evaluation metrics on analytic cases with known answers, and against a per-frame reference."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import SmplSequence, pose, world_to_camera
from emdb_core.evaluation import global_metrics as G
from emdb_core.evaluation import metrics as M
from emdb_core.evaluation.image_alignment import PhoneView, keypoint_alignment_px, silhouette_iou
from emdb_core.evaluation.phone_alignment import align_phone_to_tag
from emdb_core.evaluation.protocols import SequenceMetrics, pooled
from emdb_core.geometry.alignment import umeyama
from emdb_core.geometry.camera import rigid
from emdb_core.geometry.rotations import aa_to_matrix, geodesic_deg, random_rotation
from emdb_core.render.rasterizer import rasterize

RNG = np.random.default_rng(7)


def _body(T: int = 40, V: int = 50) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    joints = RNG.normal(0, 0.3, (T, 24, 3))
    verts = RNG.normal(0, 0.3, (T, V, 3))
    rots = aa_to_matrix(RNG.normal(0, 1.0, (T, 24, 3)))
    return joints, verts, rots


def _similarity(x: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return s * x @ R.T + t


def test_pa_metrics_vanish_under_a_similarity_transform():
    j, v, r = _body()
    R, t, s = random_rotation(RNG, np.pi), RNG.normal(0, 2, 3), 1.7
    pj, pv, pr = _similarity(j, s, R, t), _similarity(v, s, R, t), R @ r
    assert M.mpjpe_pa_mm(pj, j).max() < 1e-9
    assert M.mve_pa_mm(pv, v, pj, j).max() < 1e-9
    assert M.mpjae_pa_deg(pr, r, pj, j).max() < 1e-5
    # a pure translation leaves the pelvis-aligned errors at zero as well
    assert M.mpjpe_mm(j + t, j).max() < 1e-9 and M.mve_mm(v + t, v, j + t, j).max() < 1e-9


def test_known_joint_offset_gives_that_mpjpe():
    j, v, _ = _body()
    p = j.copy()
    p[:, 15] += [0.0, 0.024, 0.0]  # 24 mm on the head only; hips untouched
    np.testing.assert_allclose(M.mpjpe_mm(p, j), 24.0 / 24, rtol=1e-9)
    pv = v + [0.0, 0.0, 0.005]  # vertices 5 mm off while the joints (and pelvis) stay
    np.testing.assert_allclose(M.mve_mm(pv, v, j, j), 5.0, rtol=1e-9)


def test_known_angular_offset_gives_that_mpjae():
    _, _, r = _body()
    offset = aa_to_matrix(np.array([0.0, 0.0, np.radians(12.5)]))
    np.testing.assert_allclose(M.mpjae_deg(offset @ r, r), 12.5, rtol=1e-7)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_geodesic_angle_is_exact_from_zero_to_a_half_turn(dtype):
    """Identical rotations give exactly 0 (arccos of the trace had a ~0.02° float32 floor); known
    angles about random axes come back to the rounding of the inputs, near 0° and 180° too."""
    rng = np.random.default_rng(4)
    R = random_rotation(rng, np.pi, 200).astype(dtype)
    assert np.all(geodesic_deg(R, R) == 0.0)
    axes = rng.normal(size=(6, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.array([1e-4, 0.01, 1.0, 45.0, 179.0, 179.99])
    R_b = aa_to_matrix(axes * np.radians(angles)[:, None]) @ R[:6].astype(np.float64)
    tol = 1e-12 if dtype is np.float64 else 5e-6  # [deg]; float32 inputs carry ~1e-7 rad of rounding
    np.testing.assert_allclose(geodesic_deg(R_b.astype(dtype), R[:6]), angles, atol=tol, rtol=0)


def test_jitter_of_a_cubic_is_its_exact_jerk():
    fps, a = 30.0, np.array([0.4, -0.2, 0.1])
    t = np.arange(60) / fps
    joints = np.broadcast_to((t[:, None] ** 3 * a)[:, None], (60, 24, 3)).copy()
    # jerk of a t³ is 6a everywhere; 15 of 24 joints count, the zeroed ones stay in the mean
    expected = 6 * np.linalg.norm(a) * 15 / 24 / 10
    assert M.jitter(joints, fps) == pytest.approx(expected, rel=1e-6)


def test_jitter_without_translation_sees_the_body_and_not_its_path():
    """A still body carried along a cubic path: with the translation its jitter is the path's exact
    jerk, without it zero. On the body model, the EMDB engine's convention (SMPL translation
    zeroed) equals the pelvis-relative joints' jitter, because SMPL puts the pelvis at J_0(β) + trans."""
    fps, a = 30.0, np.array([0.4, -0.2, 0.1])
    t = np.arange(60) / fps
    still = np.broadcast_to(_body(1)[0], (60, 24, 3))
    moving = still + (t[:, None] ** 3 * a)[:, None]
    assert M.jitter(moving, fps) == pytest.approx(6 * np.linalg.norm(a) * 15 / 24 / 10, rel=1e-6)
    assert M.jitter_no_trans(moving, fps) == pytest.approx(0.0, abs=1e-9)
    model = BodyModel("female")
    rng = np.random.default_rng(3)
    root = 0.3 * np.sin(t[:, None] * rng.uniform(1, 4, 3))
    body = 0.2 * np.sin(t[:, None] * rng.uniform(1, 6, 69) + rng.uniform(0, 6, 69))
    betas = rng.normal(0, 1, 10)
    posed = numpy_forward(model, root, body, 3 * t[:, None] ** 3 * a, betas)["joints"]
    zero_trans = numpy_forward(model, root, body, np.zeros((60, 3)), betas)["joints"]
    assert M.jitter_no_trans(posed, fps) == pytest.approx(M.jitter(zero_trans, fps), rel=1e-4)
    assert M.jitter(posed, fps) > 1.5 * M.jitter(zero_trans, fps)


def test_acceleration_error_of_a_parabola():
    fps, c = 30.0, np.array([0.0, 1.5, 0.0])
    t = np.arange(30) / fps
    j, _, _ = _body(30)
    p = j.copy()
    p[:, 20] += t[:, None] ** 2 * c  # a = 2c on one of 24 joints, hips untouched
    np.testing.assert_allclose(M.accel_error_m_s2(p, j, fps), 2 * 1.5 / 24, rtol=1e-6)


def _reference(pj, gj, pv, gv, pr, gr):
    """Straightforward per-frame implementation of the camera-relative metrics."""
    out = {k: [] for k in ("mpjpe", "mpjpe_pa", "mve", "mve_pa", "mpjae", "mpjae_pa")}
    for t in range(len(pj)):
        pel_p, pel_g = (pj[t, 1] + pj[t, 2]) / 2, (gj[t, 1] + gj[t, 2]) / 2
        a, b, av, bv = pj[t] - pel_p, gj[t] - pel_g, pv[t] - pel_p, gv[t] - pel_g
        out["mpjpe"].append(1000 * np.mean(np.sqrt(((a - b) ** 2).sum(1))))
        out["mve"].append(1000 * np.mean(np.sqrt(((av - bv) ** 2).sum(1))))
        mu_a, mu_b = a.mean(0), b.mean(0)
        X, Y = a - mu_a, b - mu_b
        U, _, Vt = np.linalg.svd(X.T @ Y)
        Z = np.eye(3)
        Z[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T))
        R = Vt.T @ Z @ U.T
        s = np.trace(R @ X.T @ Y) / np.sum(X ** 2)
        tr = mu_b - s * R @ mu_a
        out["mpjpe_pa"].append(1000 * np.mean(np.linalg.norm(s * a @ R.T + tr - b, axis=1)))
        out["mve_pa"].append(1000 * np.mean(np.linalg.norm(s * av @ R.T + tr - bv, axis=1)))
        for key, Rp in (("mpjae", np.eye(3)), ("mpjae_pa", R)):
            ang = [np.linalg.norm(cv2.Rodrigues(Rp @ pr[t, k] @ gr[t, k].T)[0]) for k in M.MPJAE_JOINTS]
            out[key].append(np.degrees(np.mean(ang)))
    return {k: np.array(v) for k, v in out.items()}


def test_vectorised_metrics_match_a_per_frame_reference():
    gj, gv, gr = _body()
    pj, pv = gj + RNG.normal(0, 0.03, gj.shape), gv + RNG.normal(0, 0.03, gv.shape)
    pr = aa_to_matrix(RNG.normal(0, 0.2, (len(gj), 24, 3))) @ gr
    ref = _reference(pj, gj, pv, gv, pr, gr)
    got = {
        "mpjpe": M.mpjpe_mm(pj, gj),
        "mpjpe_pa": M.mpjpe_pa_mm(pj, gj),
        "mve": M.mve_mm(pv, gv, pj, gj),
        "mve_pa": M.mve_pa_mm(pv, gv, pj, gj),
        "mpjae": M.mpjae_deg(pr, gr),
        "mpjae_pa": M.mpjae_pa_deg(pr, gr, pj, gj),
    }
    for k in ref:
        np.testing.assert_allclose(got[k], ref[k], atol=1e-6, err_msg=k)
    # jitter and W-MPJPE100 against loops as well
    x = pj.copy()
    x[:, list(M.JITTER_ZEROED_JOINTS)] = 0
    jerk = [np.linalg.norm(x[t + 3] - 3 * x[t + 2] + 3 * x[t + 1] - x[t], axis=1) for t in range(len(x) - 3)]
    assert M.jitter(pj) == pytest.approx(np.mean(jerk) * 30 ** 3 / 10, abs=1e-6)
    w_ref = []
    for s in range(0, len(gj), 100):
        p, g = pj[s:s + 100], gj[s:s + 100]
        sc, R, t = umeyama(p[:2].reshape(-1, 3), g[:2].reshape(-1, 3))
        w_ref += [1000 * np.linalg.norm(sc * f @ R.T + t - h, axis=1).mean() for f, h in zip(p, g)]
    np.testing.assert_allclose(G.world_mpjpe100_mm(pj, gj), w_ref, atol=1e-6)


def test_global_metrics_on_known_trajectories():
    fps, T = 30.0, 650
    t = np.arange(T) / fps
    gt = RNG.normal(0, 0.2, (24, 3)) + np.stack([np.cos(t), np.zeros(T), np.sin(t)], 1)[:, None] * 3
    verts = gt[:, :8].copy()
    R, tr = random_rotation(RNG, np.pi), RNG.normal(0, 5, 3)
    moved = _similarity(gt, 1.0, R, tr)
    for key, v in G.glamr_window_errors(moved, gt, _similarity(verts, 1.0, R, tr), verts, fps).items():
        assert np.abs(v).max() < 1e-6, key
    assert G.world_mpjpe100_mm(_similarity(gt, 0.8, R, tr), gt).max() < 1e-6
    assert G.rte_percent(moved[:, 0], gt[:, 0]).max() < 1e-6
    # a drift of v m/s: within each GLAMR window the error grows as |v| × time since the window start
    v = np.array([0.05, 0.0, 0.0])
    drifting = gt + (t[:, None] * v)[:, None]
    g = G.glamr_window_errors(drifting, gt, verts, verts, fps)["g_mpjpe_mm"]
    expected = 1000 * 0.05 * (np.arange(T) % 300) / fps
    np.testing.assert_allclose(g, expected, atol=1e-6)
    # loop closure: a circle that ends 0.3 m from its start
    loop = np.stack([np.cos(t / t[-1] * 2 * np.pi), np.zeros(T), np.sin(t / t[-1] * 2 * np.pi)], 1) * 5
    loop[-1] += [0.3, 0, 0]
    d = G.loop_closure_drift(loop)
    assert d.drift_m == pytest.approx(0.3, abs=1e-9)
    assert d.percent == pytest.approx(100 * 0.3 / G.path_length_m(loop))


def test_foot_sliding_measures_prediction_motion_on_contact_frames():
    T = 20
    gt = np.zeros((T, 6890, 3))
    gt[10:, 3216] += np.arange(10)[:, None] * [0.05, 0, 0]  # this foot lifts and moves from frame 10
    pred = gt.copy()
    pred[:, list(G.FOOT_VERTICES)] += np.arange(T)[:, None, None] * [0.0, 0.0, 0.004]  # 4 mm per frame everywhere
    slide = G.foot_sliding_mm(pred, gt)
    assert len(slide) == 4 * (T - 1) - 9  # the moving vertex is out of contact on its 9 moving steps
    np.testing.assert_allclose(slide, 4.0, rtol=1e-9)


def test_rte_of_a_scaled_trajectory():
    gt = np.stack([np.linspace(0, 10, 101), np.zeros(101), np.zeros(101)], 1)  # 10 m straight line
    pred = gt * [1.1, 1, 1]  # 10 % too long, rigid alignment centres it: error |x - 5| × 0.1
    expected = 100 * np.abs(gt[:, 0] - 5) * 0.1 / 10
    np.testing.assert_allclose(G.rte_percent(pred, gt), expected, atol=1e-9)


def test_phone_alignment_recovers_the_transform_and_offset():
    T = 120
    R_iw, t_iw = random_rotation(RNG, np.pi), RNG.normal(0, 1, 3)
    R_o, t_o = random_rotation(RNG, 0.3), np.array([0.0, 0.06, 0.01])
    T_arkit_phone = np.stack([rigid(random_rotation(RNG, 0.6), RNG.normal(0, 0.5, 3)) for _ in range(T)])
    T_world_phone = rigid(R_iw, t_iw) @ T_arkit_phone
    T_world_tag = T_world_phone @ rigid(R_o, R_o @ t_o)
    T_world_tag[::7] = np.nan  # unseen frames
    a = align_phone_to_tag(T_arkit_phone, T_world_tag)
    np.testing.assert_allclose(a.T_world_arkit[:3, :3], R_iw, atol=1e-6)
    np.testing.assert_allclose(a.t_offset, t_o, atol=1e-6)
    assert a.pos_err_m.max() < 1e-6 and len(a.frames) == T - len(range(0, T, 7))
    noisy = T_world_tag.copy()
    noisy[:, :3, 3] += RNG.normal(0, 0.01, (T, 3))
    b = align_phone_to_tag(T_arkit_phone, noisy)
    assert 0.008 < b.pos_err_m.mean() < 0.02  # about the 1 cm per-axis noise, minus what the fit absorbs
    root_arkit = RNG.normal(0, 1, (50, 3))
    root_world = root_arkit @ R_iw.T + t_iw + RNG.normal(0, 0.01, (50, 3))
    c = align_phone_to_tag(T_arkit_phone, noisy, root_arkit, root_world)
    assert 0.01 < c.root_err_m.mean() < 0.02  # E||N(0, 1 cm I)|| = 1.6 cm
    np.testing.assert_allclose(c.T_world_arkit[:3, 3], t_iw, atol=0.01)


def test_world_to_camera_matches_moving_the_posed_body():
    model = {"female": BodyModel("female")}
    T = 6
    seq = SmplSequence(RNG.normal(0, 0.5, (T, 3)), RNG.normal(0, 0.2, (T, 69)), RNG.normal(0, 1, (T, 3)),
                       RNG.normal(0, 1, (T, 10)), "female")
    T_cam_world = np.stack([rigid(random_rotation(RNG, 3.0), RNG.normal(0, 2, 3)) for _ in range(T)])
    a = pose(seq, model.get).transformed(T_cam_world)
    b = pose(world_to_camera(seq, T_cam_world, model.get), model.get)
    assert np.abs(a.joints - b.joints).max() < 1e-5 and np.abs(a.vertices - b.vertices).max() < 1e-5
    assert np.abs(a.rot_global - b.rot_global).max() < 1e-5
    with pytest.raises(ValueError, match="poses_body"):
        SmplSequence(np.zeros((2, 3)), np.zeros((2, 60)), np.zeros((2, 3)), np.zeros(10))


def test_pooling_over_frames_and_sequences():
    a = SequenceMetrics("a", {"e": np.array([1.0, 3.0])}, {"jitter": 2.0})
    b = SequenceMetrics("b", {"e": np.array([5.0])}, {"jitter": 4.0})
    p = pooled([a, b])
    assert p["e"] == pytest.approx((3.0, np.std([1, 3, 5])))
    assert p["jitter"] == pytest.approx((3.0, 1.0))


def _front_view(width: int, height: int, n: int, shift_m: float = 0.0) -> PhoneView:
    """Cameras at the origin looking down +z (OpenCV), moved by ``shift_m`` along x."""
    K = np.array([[0.8 * width, 0, (width - 1) / 2], [0, 0.8 * width, (height - 1) / 2], [0, 0, 1.0]])
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, 0, 3] = -shift_m  # world -> camera: the camera moved by +shift_m
    return PhoneView(K, T, width, height)


def test_image_alignment_measures_a_known_camera_error():
    """The truth seen through its own camera aligns exactly (0 px, IoU 1); a release camera 5 cm to
    the side of a body 3 m away moves every joint by f·0.05/z px and lowers the IoU."""
    model = BodyModel("male")
    n = 3
    rot = np.tile([np.pi, 0.0, 0.0], (n, 1))  # upright in OpenCV's y-down camera frame
    o = numpy_forward(model, rot, np.zeros((n, 69)), np.tile([0.0, 0.0, 3.0], (n, 1)), np.zeros(10))
    joints, verts = o["joints"], o["vertices"]
    truth = _front_view(640, 480, n)
    assert np.abs(keypoint_alignment_px(joints, truth, joints, truth)).max() < 1e-9
    moved = _front_view(640, 480, n, shift_m=0.05)
    expected = 0.8 * 640 * 0.05 / joints[..., 2]
    np.testing.assert_allclose(keypoint_alignment_px(joints, moved, joints, truth), expected.mean(axis=1), rtol=1e-9)

    def mask(i):
        return rasterize(verts[i], model.faces, truth.K, truth.width, truth.height).mask

    frames = np.arange(n)
    iou_same = silhouette_iou(verts, model.faces, truth, mask, frames)
    iou_moved = silhouette_iou(verts, model.faces, moved, mask, frames)
    assert np.all(iou_same > 0.97) and np.all(iou_moved < iou_same - 0.05), (iou_same, iou_moved)
