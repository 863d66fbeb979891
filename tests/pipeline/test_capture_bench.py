"""The capture bench: recorded motion in (both layouts, resampling, the preamble blend, bad files),
smooth procedural motion, the EM error model (distortion field, range-noise law, bias), the
phone's errors in time (ARKit, keypoints, depth) and the person the body model cannot represent."""

from __future__ import annotations

import hashlib
import pickle

import numpy as np
import pytest

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.evaluation.metrics import JITTER_ZEROED_JOINTS, jitter
from emdb_core.evaluation.phone_alignment import align_phone_to_tag
from emdb_core.geometry.rotations import aa_to_matrix, geodesic_deg
from emdb_core.io.errors import InputFileError
from emdb_core.synthetic.apriltag_recordings import hand_motion
from emdb_core.synthetic.em_errors import EMHardware, corrupt, range_sigmas
from emdb_core.synthetic.motion import ACTIVITIES, BLEND_S, BLEND_START_S, ProceduralMotion
from emdb_core.synthetic.phone import SWAPS, DetectorErrors, LidarError, arkit_estimate, bursts
from emdb_core.synthetic.profiles import PROFILES
from emdb_core.synthetic.recorded_motion import read_motion, sanitise_name, write_example_amass
from emdb_core.synthetic.simulate import SimConfig, simulate
from emdb_core.synthetic.smooth_field import SmoothField
from emdb_core.synthetic.subject import body_track, make_subject

EVERYDAY = ("walk_loop", "arm_rotations", "leg_raises", "lunges", "crouches", "range_of_motion")
IMPACT = ("jog_circle", "jumps", "stairs")
ELBOW = 18  # SMPL joint index of the left elbow


@pytest.fixture(scope="module")
def female():
    return BodyModel("female")


def _frame_jerk(joints: np.ndarray) -> np.ndarray:
    """Per-frame jitter (T-3,) [10 m/s³] with the metric's zeroed joints."""
    x = joints.copy()
    x[:, list(JITTER_ZEROED_JOINTS)] = 0.0
    return np.linalg.norm(x[3:] - 3 * x[2:-1] + 3 * x[1:-2] - x[:-3], axis=-1).mean(axis=1) * 30 ** 3 / 10


def _sinusoid_amass(path, fps=120.0, seconds=3.0, gender="male", **replace):
    """An AMASS-layout SMPL-H file: the left elbow bends as 0.6 sin(2π 0.5 t) about x, the root walks +x."""
    t = np.arange(int(round(seconds * fps)) + 1) / fps
    poses = np.zeros((len(t), 156))
    poses[:, 3 * ELBOW] = 0.6 * np.sin(2 * np.pi * 0.5 * t)
    trans = np.stack([0.5 * t, np.zeros_like(t), np.full_like(t, 0.9)], axis=1)
    data = dict(poses=poses, trans=trans, betas=np.linspace(-1, 1, 16), mocap_framerate=np.float64(fps),
                gender=np.str_(gender))
    data.update(replace)
    np.savez(path, **data)
    return path, t


def test_both_layouts_read(tmp_path, female):
    amass = write_example_amass(tmp_path / "My Walk (take 2).npz", "walk_loop", 2.0, "female", betas=np.full(10, 0.3))
    a = read_motion(amass)
    assert a.poses.shape == (241, 24, 3) and a.fps == 120.0 and a.gender == "female" and a.z_up
    assert a.name == "my_walk_take_2" and np.allclose(a.betas, 0.3) and a.seconds == pytest.approx(2.0)
    smpl72 = tmp_path / "smpl.npz"
    np.savez(smpl72, poses=a.poses.reshape(-1, 72), trans=a.trans, betas=np.zeros(10), mocap_framerate=60.0,
             gender="male")
    assert np.allclose(read_motion(smpl72).poses, a.poses)
    placed = a.placed(female)
    emdb = tmp_path / "P3_walk_data.pkl"
    with open(emdb, "wb") as fh:
        pickle.dump({"gender": "female", "smpl": {"poses_root": placed.poses[::4, 0],
                                                   "poses_body": placed.poses[::4, 1:].reshape(-1, 69),
                                                   "trans": placed.trans[::4], "betas": placed.betas}}, fh)
    e = read_motion(emdb)
    assert e.fps == 30.0 and not e.z_up and e.poses.shape == (61, 24, 3)
    again = e.placed(female)  # already placed: re-placing it changes nothing but the floor's percentile
    assert np.allclose(again.trans[:, [0, 2]], placed.trans[::4, [0, 2]], atol=1e-6)
    assert np.allclose(again.trans[:, 1], placed.trans[::4, 1], atol=2e-3)
    assert np.allclose(aa_to_matrix(again.poses), aa_to_matrix(placed.poses[::4]), atol=1e-6)


def test_placement_faces_the_phone_on_the_floor(tmp_path, female):
    m = read_motion(write_example_amass(tmp_path / "walk.npz", "walk_loop", 3.0)).placed(female)
    fwd = aa_to_matrix(m.poses[0, 0]) @ [0.0, 0.0, 1.0]
    assert fwd[2] > 0.99 and np.allclose(m.trans[0, [0, 2]], 0.0)
    out = numpy_forward(female, m.poses[:, 0], m.poses[:, 1:].reshape(-1, 69), m.trans, m.betas)
    lowest = out["vertices"][:, :, 1].min(axis=1)
    assert abs(np.percentile(lowest, 5)) < 0.02  # feet on the floor, y up
    assert np.ptp(out["joints"][:, 0, 1]) < 0.1  # walking stays at one height (the world is y up)


def test_resampling_exact_on_a_sinusoid(tmp_path, female):
    path, _ = _sinusoid_amass(tmp_path / "sine.npz", seconds=5.0)
    m = read_motion(path).placed(female)
    t0 = BLEND_START_S + BLEND_S  # the preamble has faded out
    on_frames = t0 + np.arange(60) / 30.0  # 30 fps times fall on every 4th 120 Hz sample
    elbow = m.frames(on_frames).poses_body.reshape(-1, 23, 3)[:, ELBOW - 1]
    truth = 0.6 * np.sin(2 * np.pi * 0.5 * (on_frames - BLEND_START_S))
    assert np.abs(elbow[:, 0] - truth).max() < 1e-9 and np.abs(elbow[:, 1:]).max() < 1e-12
    between = t0 + (np.arange(60) + 0.37) / 30.0  # SLERP about one axis interpolates the angle linearly
    got = m.frames(between).poses_body.reshape(-1, 23, 3)[:, ELBOW - 1, 0]
    bound = 0.6 * (2 * np.pi * 0.5) ** 2 * (1 / 120) ** 2 / 8  # linear interpolation error of a sinusoid
    assert np.abs(got - 0.6 * np.sin(np.pi * (between - BLEND_START_S))).max() <= bound * 1.01


def test_preamble_blend_has_no_jerk_spike(tmp_path, female):
    path = write_example_amass(tmp_path / "lunges.npz", "lunges", 8.0, "female")
    m = read_motion(path)
    subject = make_subject("P0", "female", np.random.default_rng(0), female, PROFILES["clean"], np.zeros(3), m.betas)
    t = np.arange(0, BLEND_START_S + m.seconds, 1 / 30)
    track = body_track(subject, m.placed(female), t, np.zeros(2), 0.0)
    jerk = _frame_jerk(numpy_forward(female, track.poses_root, track.poses_body, track.trans, m.betas)["joints"])
    tt = t[3:]
    blend = (tt > BLEND_START_S) & (tt < BLEND_START_S + BLEND_S + 0.1)
    motion = tt > BLEND_START_S + BLEND_S + 0.1
    assert jerk[blend].max() < np.percentile(jerk[motion], 99), (jerk[blend].max(), np.percentile(jerk[motion], 99))


def test_procedural_activities_are_smooth(female):
    subject = make_subject("P0", "male", np.random.default_rng(0), female, PROFILES["paper"], np.zeros(3))
    t = np.arange(0, 12, 1 / 30)
    for name in ACTIVITIES:
        track = body_track(subject, ProceduralMotion(name, 1), t, np.zeros(2), 0.0)
        j = jitter(numpy_forward(female, track.poses_root, track.poses_body, track.trans, subject.betas)["joints"])
        assert j <= (5.0 if name in EVERYDAY else 15.0), (name, j)


def test_every_activitys_truth_reaches_human_ranges_and_passes_the_fit_checks():
    """Both genders, two seeds: the truth of every procedural activity stays inside the joint ranges
    (no excess at all), takes no root step a person cannot, and the fast activities reach what people
    do: a jog's knees past 100°, a full squat's past 140°, elbows past 140° and the forearm turned 75°."""
    from scipy.spatial.transform import Rotation

    from emdb_core.body.joint_ranges import JOINT_RANGES, anatomical_angles
    from emdb_core.body.sequence import SmplSequence
    from emdb_core.fitting import checks

    t = np.arange(0, 12, 1 / 30)
    reach = {}
    for gender, seed in (("male", 0), ("female", 1)):
        model = BodyModel(gender)
        subject = make_subject("P0", gender, np.random.default_rng(seed), model, PROFILES["paper"], np.zeros(3))
        for name in ACTIVITIES:
            track = body_track(subject, ProceduralMotion(name, seed), t, np.zeros(2), 0.0)
            truth = SmplSequence(track.poses_root, track.poses_body, track.trans, subject.betas, gender, "world")
            assert checks.joint_limit_excess_rad(truth.poses_body).max() == 0, (gender, name)
            assert checks.within_joint_limits(truth).passed and checks.finite_and_bounded(truth, "stage2").passed
            for r in JOINT_RANGES:
                R = Rotation.from_rotvec(track.poses_body[:, r.index:r.index + 3]).as_matrix()
                a = np.degrees(np.abs(anatomical_angles(R, r.axes))).max(axis=0)
                reach[name, r.joint.split("_")[1]] = np.maximum(reach.get((name, r.joint.split("_")[1]), 0), a)
    assert reach["jog_circle", "knee"][0] > 100 and reach["crouches", "knee"][0] > 140
    assert reach["range_of_motion", "elbow"][0] > 140 and reach["range_of_motion", "elbow"][2] > 75


@pytest.mark.parametrize("change, field, message", [
    (dict(poses=np.zeros((361, 50))), "poses", "expected .T, 156. SMPL-H"),
    (dict(trans=np.zeros((10, 3))), "trans", "shape"),
    (dict(mocap_framerate=np.float64("nan")), "mocap_framerate", "NaN"),
    (dict(gender=np.str_("robot")), "gender", "unknown gender"),
    (dict(betas=np.zeros(5)), "betas", "at least 10 betas"),
])
def test_bad_amass_files_named(tmp_path, change, field, message):
    path, _ = _sinusoid_amass(tmp_path / "bad.npz", **change)
    with pytest.raises(InputFileError, match=rf"bad.npz \[{field}\]: .*{message}"):
        read_motion(path)


def test_bad_motion_files_named(tmp_path):
    nan, _ = _sinusoid_amass(tmp_path / "nan.npz")
    data = dict(np.load(nan))
    data["poses"][5, 7] = np.nan
    np.savez(nan, **data)
    with pytest.raises(InputFileError, match=r"nan.npz \[poses\]: contains NaN"):
        read_motion(nan)
    short, _ = _sinusoid_amass(tmp_path / "short.npz", seconds=0.5)
    with pytest.raises(InputFileError, match=r"short.npz \[poses\]: motion of 0.50 s is shorter than 1 s"):
        read_motion(short)
    jump, _ = _sinusoid_amass(tmp_path / "jump.npz")
    data = dict(np.load(jump))
    data["trans"][100:] += [100.0, 0.0, 0.0]  # a root that leaps 100 m between two frames
    np.savez(jump, **data)
    with pytest.raises(InputFileError, match=r"jump.npz \[trans\]: the root moves 1200\d.\d m/s between frames 99 "
                                             r"and 100, faster than any person \(12.5 m/s\)"):
        read_motion(jump)
    other = tmp_path / "other.npz"
    np.savez(other, positions=np.zeros((10, 3)))
    with pytest.raises(InputFileError, match=r"other.npz: unknown layout"):
        read_motion(other)
    with pytest.raises(InputFileError, match=r"motion.bvh: unknown motion file type"):
        read_motion(tmp_path / "motion.bvh")
    pkl = tmp_path / "bad_data.pkl"
    with open(pkl, "wb") as fh:
        pickle.dump({"gender": "male", "smpl": {"poses_root": np.zeros((40, 3)), "poses_body": np.zeros((40, 60)),
                                                "trans": np.zeros((40, 3)), "betas": np.zeros(10)}}, fh)
    with pytest.raises(InputFileError, match=r"bad_data.pkl \[poses_body\]: shape \(40, 60\)"):
        read_motion(pkl)
    assert sanitise_name("..//Über Walk!!") == "ber_walk" and sanitise_name("___") == "motion"


def test_smooth_field_has_its_size_and_length():
    rng = np.random.default_rng(4)
    f = SmoothField.draw(rng, 3, 3, length_m=0.3, rms=0.004)
    x = rng.uniform(-5, 5, (20000, 3))
    rms = np.sqrt((f(x) ** 2).mean(axis=0))
    assert np.allclose(rms, 0.004, rtol=0.08), rms
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    def corr(r):
        return (f(x) * f(x + r * d)).mean() / (f(x) ** 2).mean()

    assert corr(0.3) == pytest.approx(np.exp(-0.5), abs=0.08) and corr(1.2) < 0.1
    step = np.linalg.norm(f(x + 0.001 * d) - f(x), axis=1)  # smooth: 1 mm moves it by ~rms·δ/ℓ
    assert np.percentile(step, 99) < 4 * 0.004 * 0.001 / 0.3 * np.sqrt(3)


def _noise_only(**kw):
    base = dict(em_distortion_m=0.0, em_distortion_deg=0.0, em_bias_m=0.0, em_bias_deg=0.0)
    return PROFILES["paper"].override(**{**base, **kw})


def test_range_noise_law():
    noise = _noise_only(em_range_sigma_m=0.002, em_range_sigma_deg=0.3)
    sig_p, sig_r = range_sigmas(noise, np.array([0.5, 1.0]))
    assert np.allclose(sig_p, [0.002, 0.032]) and np.allclose(np.degrees(sig_r), [0.3, 2.4])
    rng = np.random.default_rng(0)
    T = 20000
    p = np.zeros((T, 2, 3))
    p[:, 0, 0], p[:, 1, 0] = 0.5, 1.0
    R = np.broadcast_to(np.eye(3), (T, 2, 3, 3))
    hw = EMHardware.draw(noise, rng)
    p_m, R_m = corrupt(p, R, 60.0, noise, hw, rng)
    rms = np.sqrt((np.linalg.norm(p_m - p, axis=-1) ** 2).mean(axis=0))
    ang = np.sqrt((geodesic_deg(R_m, R) ** 2).mean(axis=0))
    assert np.allclose(rms, [0.002, 0.032], rtol=0.05) and np.allclose(ang, [0.3, 2.4], rtol=0.05)
    filtered = noise.override(em_filter_hz=5.0)
    p_f, _ = corrupt(p, R, 60.0, filtered, hw, rng)
    d = p_f[:, 0] - p[:, 0]
    assert np.sqrt((d ** 2).sum(-1).mean()) == pytest.approx(0.002, rel=0.1)  # the filter keeps σ the output RMS
    assert np.abs(np.diff(d, axis=0)).mean() < 0.3 * np.abs(np.diff(p_m[:, 0] - p[:, 0], axis=0)).mean()


def test_distortion_is_static_and_sized():
    noise = PROFILES["paper"].override(em_range_sigma_m=0.0, em_range_sigma_deg=0.0, em_bias_m=0.0, em_bias_deg=0.0)
    rng = np.random.default_rng(1)
    p = rng.uniform(-1, 1, (4000, 2, 3))
    p[:, 1] = p[:, 0]  # a second sensor at the same places: the same error
    R = np.broadcast_to(np.eye(3), (4000, 2, 3, 3))
    p_m, R_m = corrupt(p, R, 60.0, noise, EMHardware.draw(noise, rng), rng)
    assert np.allclose(p_m[:, 0], p_m[:, 1]) and np.allclose(R_m[:, 0], R_m[:, 1])
    rms = np.sqrt((np.linalg.norm(p_m[:, 0] - p[:, 0], axis=-1) ** 2).mean())
    ang = np.sqrt((geodesic_deg(R_m[:, 0], R[:, 0]) ** 2).mean())
    assert rms == pytest.approx(noise.em_distortion_m, rel=0.25) and ang == pytest.approx(
        noise.em_distortion_deg, rel=0.25
    )
    hw = EMHardware.draw(noise.override(em_bias_m=0.003), rng)
    assert np.sqrt((hw.bias_p ** 2).sum(1).mean()) == pytest.approx(0.003, rel=0.4)


def test_person_is_not_the_body_model(female):
    subject = make_subject("P0", "female", np.random.default_rng(2), female, PROFILES["paper"], np.zeros(3))
    person = subject.person
    assert np.sqrt((person.surface_m ** 2).mean()) == pytest.approx(0.012, rel=0.3)
    rest = female.rest_vertices(subject.betas)
    dressed = person.clothed(rest, female.faces, 0.0)
    off = np.linalg.norm(dressed - rest, axis=1)
    assert off[person.cloth_on].mean() > off[~person.cloth_on].mean() + 0.01  # the clothes stand off the skin
    assert not np.allclose(person.clothed(rest, female.faces, 2.0), dressed)  # and move
    out = numpy_forward(female, np.zeros((1, 3)), np.zeros((1, 69)), np.zeros((1, 3)), subject.betas)
    kp = person.keypoints(out["joints"], out["vertices"], out["rot_global"])[0]
    hips = kp[[9, 12]] - out["joints"][0, [2, 1]]
    assert (hips[:, 1] > 0.03).all() and hips[0, 0] < 0 < hips[1, 0]  # annotated hips: higher and wider
    assert {i for pair in SWAPS for a, b in pair for i in (a, b)} == {2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14, 19, 20,
                                                                     21, 22, 23, 24}


def test_recorded_motion_simulates_deterministically(tmp_path):
    write_example_amass(tmp_path / "motions" / "Crouch.npz", "crouches", 1.5, "male")
    digests = []
    for run in ("a", "b"):
        cfg = SimConfig(out=tmp_path / run / "raw", gt_out=tmp_path / run / "gt", width=48, height=36, studio_cameras=2,
                        apriltag_seconds=2.0, calibration_seconds=1.0, calibration_fps=10.0, studio_fps=5.0,
                        motions=[tmp_path / "motions"])
        list(simulate(cfg))
        digests.append({str(p.relative_to(tmp_path / run)): hashlib.sha256(p.read_bytes()).hexdigest()
                        for p in sorted((tmp_path / run).rglob("*")) if p.is_file()})
    assert digests[0] == digests[1]
    assert "raw/P0/00_crouch/meta.json" in digests[0] and "gt/P0/00_crouch/P0_00_crouch_data.pkl" in digests[0]


def _third_difference_norm(x: np.ndarray) -> float:
    """Mean |x[t+3] - 3x[t+2] + 3x[t+1] - x[t]| of a (T, 3) series."""
    return float(np.linalg.norm(x[3:] - 3 * x[2:-1] + 3 * x[1:-2] - x[:-3], axis=1).mean())


def test_arkit_errs_as_the_paper_measured_and_smoothly_in_time():
    """The paper's protocol (the phone against an Apriltag on it, 15 s, after the rigid alignment)
    gives its 1.8 ± 0.9 cm and 0.4 ± 0.2°; the error's jerk is exactly its white part's (a white
    series of per-axis σ has third differences of σ√20, whose 3-D norm averages 1.596·σ√20): the
    wobble and the drift add none."""
    noise = PROFILES["paper"]
    fps, t = 30.0, np.arange(450) / 30.0
    pos, rot, jerk = [], [], []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        T_true = hand_motion(t, np.array([0.0, 1.2, 0.0]), rng, 15.0)
        T_est = arkit_estimate(T_true, fps, noise, rng)
        a = align_phone_to_tag(T_est, T_true)
        pos.append(a.pos_err_m.mean())
        rot.append(a.rot_err_deg.mean())
        jerk.append(_third_difference_norm(T_est[:, :3, 3] - T_true[:, :3, 3]))
    assert 0.9 <= 100 * np.mean(pos) <= 2.7 and 0.2 <= np.mean(rot) <= 0.6, (pos, rot)
    white = 1.596 * np.sqrt(20) * noise.arkit_jitter_m / np.sqrt(3)
    assert np.mean(jerk) == pytest.approx(white, rel=0.1)
    old_style = noise.arkit_pos_sigma_m / np.sqrt(3) * np.sqrt(20) * 1.596  # 2 cm new in every frame
    assert np.mean(jerk) < 0.02 * old_style


def test_keypoint_and_depth_errors_have_their_time_structure():
    """Keypoint errors: RMS ``kp_size_sigma``, of which the share ``kp_white_share`` of the
    variance is new in every frame: the frame-to-frame difference has variance
    2σ²(w + (1-w)(1-ρ)) with ρ = exp(-Δt²/2τ²). Failures at their rates, in runs of
    ``kp_failure_s``. Depth errors: shared by neighbouring pixels and slow in time, with the white
    part on top."""
    noise = PROFILES["paper"]
    rng = np.random.default_rng(2)
    t = np.arange(20000) / 30.0
    detector = DetectorErrors.draw(t, noise, rng)
    e = detector.error
    sigma, w = noise.kp_size_sigma, noise.kp_white_share
    assert e.std() == pytest.approx(sigma, rel=0.1)
    rho = np.exp(-(1 / 30.0) ** 2 / (2 * noise.kp_time_s ** 2))
    assert np.diff(e, axis=0).var() == pytest.approx(2 * sigma ** 2 * (w + (1 - w) * (1 - rho)), rel=0.1)
    run = noise.kp_failure_s * 30
    for events, rate in ((detector.outlier, noise.kp_outlier_rate), (detector.miss, noise.kp_miss_rate),
                         (bursts(rng, 200000, (), noise.kp_swap_rate, run), noise.kp_swap_rate)):
        assert events.mean() == pytest.approx(rate, rel=0.3)
        starts = (events[1:] & ~events[:-1]).sum()
        assert events.sum() / max(starts, 1) == pytest.approx(run, rel=0.3)
    shared = LidarError(noise.override(depth_white_rel_sigma=0.0), rng)
    d0, d1 = shared(192, 144, 0.0), shared(192, 144, 1 / 30.0)
    sigma = noise.depth_rel_sigma
    assert 0.3 * sigma < d0.std() < 2.0 * sigma  # one draw of a smooth field: its RMS over space varies
    assert np.std(d1 - d0) < 0.1 * sigma  # slow in time
    assert np.corrcoef(d0[:, :-1].ravel(), d0[:, 1:].ravel())[0, 1] > 0.9  # shared by neighbours
    white = LidarError(noise.override(depth_rel_sigma=0.0), rng)(192, 144, 0.0)
    assert white.std() == pytest.approx(noise.depth_white_rel_sigma, rel=0.05)
