"""Procedural SMPL motion at arbitrary times: an activity library echoing EMDB's sequence tables,
and the preamble every sequence starts with.

Every sequence starts with a T-pose facing the camera (+z) and claps at :data:`CLAP_S` (hands meet
with a velocity reversal, a wrist acceleration spike: the sync signal). From
:data:`BLEND_START_S` the motion plays, faded in over :data:`BLEND_S` by a quintic smootherstep
weight on every joint rotation (SLERP) and on the root position, so the transition is twice
continuously differentiable. Activities are written as intrinsic XYZ Euler angles per joint,
clamped to :data:`JOINT_LIMITS_DEG`, except the knees and elbows, which are written as anatomical
angles (flexion, floating, axial; :mod:`emdb_core.body.joint_ranges`) clamped to the human ranges
that the fits are checked against. The activities reach those ranges (a full squat's knees, the
elbow's flexion and the forearm's twist) at the speeds of real motion (``docs/simulator.md``:
running gait after Novacheck 1998); their kinks (clamps, half-wave gaits, segment switches, the
start from rest) are removed by a Gaussian low-pass of :data:`SMOOTHING_S` on a dense grid and a
cubic spline through it, so every activity is C² in time. Root translation is horizontal here; the
simulator sets the height from foot contact.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from emdb_core.body.joint_ranges import JOINT_RANGES, from_anatomical
from emdb_core.body.openpose import BODY25_VERTEX_IDS
from emdb_core.body.skeleton import JOINT, NUM_JOINTS
from emdb_core.geometry.rotations import euler_xyz_to_aa

CLAP_S = 1.6
BLEND_START_S = 2.1  # the clap's rebound is over; the motion's first frame plays here
BLEND_S = 2.0  # fade-in of the motion over the preamble
SMOOTHING_S = 0.06  # Gaussian sigma of the activities' low-pass
GRID_HZ = 240.0

# (min, max) per Euler axis, degrees; joints not listed: +-40. Knees and elbows: anatomical angles
# (flexion, floating, axial) within their human ranges.
ANATOMICAL = {r.joint: r for r in JOINT_RANGES}
JOINT_LIMITS_DEG = {
    "left_hip": ((-120, 40), (-40, 40), (-20, 60)), "right_hip": ((-120, 40), (-40, 40), (-60, 20)),
    "left_ankle": ((-40, 40), (-20, 20), (-20, 20)), "right_ankle": ((-40, 40), (-20, 20), (-20, 20)),
    "left_shoulder": ((-120, 120), (-120, 40), (-100, 60)), "right_shoulder": ((-120, 120), (-40, 120), (-60, 100)),
    "spine1": ((-30, 50), (-30, 30), (-25, 25)), "spine2": ((-20, 30), (-25, 25), (-20, 20)),
    "spine3": ((-20, 30), (-25, 25), (-20, 20)), "neck": ((-40, 40), (-50, 50), (-30, 30)),
} | {name: (r.flexion_deg, r.floating_deg, r.axial_deg) for name, r in ANATOMICAL.items()}


@dataclass
class MotionSample:
    """Euler angles (T, 24, 3) [deg], root yaw (T,) [rad], root horizontal position (T, 2) (x, z) [m],
    extra height (T,) [m] (jumps) and ground height under the subject (T,) [m]."""

    euler_deg: np.ndarray
    yaw: np.ndarray
    xz: np.ndarray
    lift: np.ndarray
    ground: np.ndarray


def _zeros(t: np.ndarray) -> MotionSample:
    n = len(t)
    return MotionSample(np.zeros((n, NUM_JOINTS, 3)), np.zeros(n), np.zeros((n, 2)), np.zeros(n), np.zeros(n))


def _set(m: MotionSample, joint: str, axis: int, value: np.ndarray) -> None:
    m.euler_deg[:, JOINT[joint], axis] += value


def _arms_down(m: MotionSample, amount: float = 70.0) -> None:
    _set(m, "left_shoulder", 2, -amount)
    _set(m, "right_shoulder", 2, amount)


def _gait(m: MotionSample, phase: np.ndarray, hip: float, knee: float, arm: float, elbow: float) -> None:
    s = np.sin(phase)
    _set(m, "left_hip", 0, -hip * s)
    _set(m, "right_hip", 0, hip * s)
    _set(m, "left_knee", 0, knee * np.clip(np.sin(phase + 1.2), 0, None))
    _set(m, "right_knee", 0, knee * np.clip(np.sin(-phase + 1.2), 0, None))
    _set(m, "left_ankle", 0, 10 * np.sin(phase + 0.5))
    _set(m, "right_ankle", 0, -10 * np.sin(phase + 0.5))
    _arms_down(m)
    _set(m, "left_shoulder", 0, arm * s)
    _set(m, "right_shoulder", 0, -arm * s)
    _set(m, "left_elbow", 0, elbow)
    _set(m, "right_elbow", 0, elbow)
    _set(m, "spine2", 1, 4 * s)


def _along_path(m: MotionSample, t: np.ndarray, path: Callable[[np.ndarray], np.ndarray], speed: float) -> np.ndarray:
    """Move along ``path(s)`` (arc-length param, returns (n, 2)) at ``speed``; heading = tangent."""
    s = speed * t
    xz = path(s)
    d = path(s + 0.05) - xz
    m.xz[:] = xz
    m.yaw[:] = np.unwrap(np.arctan2(d[:, 0], d[:, 1]))
    return s


def _loop(radius_x: float, radius_z: float) -> Callable[[np.ndarray], np.ndarray]:
    """A closed loop that starts at the origin heading +x and returns to it."""
    def path(s: np.ndarray) -> np.ndarray:
        a = s / (np.pi * (radius_x + radius_z)) * np.pi  # approx. arc length -> angle
        return np.stack([radius_x * np.sin(a), radius_z * (np.cos(a) - 1.0)], axis=1)
    return path


def walk_loop(t: np.ndarray, rng: np.random.Generator) -> MotionSample:
    m = _zeros(t)
    s = _along_path(m, t, _loop(1.4, 1.0), 1.0)
    _gait(m, 2 * np.pi * s / 1.3, 28, 55, 25, 15)
    return m


def jog_circle(t: np.ndarray, rng: np.random.Generator) -> MotionSample:
    """Jogging at 3 m/s, 2.1 m strides (1.43 Hz, a cadence of 171 steps/min): knees flex to about
    110° in swing and 35° in stance, the elbows swing about 90° of flexion, the forearms turned
    thumb-up (Novacheck 1998's jogging kinematics)."""
    m = _zeros(t)
    s = _along_path(m, t, _loop(2.5, 2.0), 3.0)
    phase = 2 * np.pi * s / 2.1
    _gait(m, phase, 45, 125, 40, 90)
    for side, sign in (("left", 1), ("right", -1)):
        _set(m, f"{side}_knee", 0, 35 * np.clip(np.sin(sign * phase - 1.2), 0, None))  # stance: the landing's give
        _set(m, f"{side}_elbow", 0, 15 * sign * np.sin(phase))
        _set(m, f"{side}_elbow", 2, 40)
    m.lift[:] = 0.05 * np.abs(np.sin(phase))
    _set(m, "spine1", 0, 10)
    return m


def arm_rotations(t: np.ndarray, rng: np.random.Generator) -> MotionSample:
    m = _zeros(t)
    w = 2 * np.pi * 0.6
    r = np.clip(t / 1.0, 0, 1) * 50
    _set(m, "left_shoulder", 0, r * np.sin(w * t))
    _set(m, "left_shoulder", 2, r * np.cos(w * t) - 10)
    _set(m, "right_shoulder", 0, r * np.sin(w * t + np.pi))
    _set(m, "right_shoulder", 2, -r * np.cos(w * t + np.pi) + 10)
    return m


def leg_raises(t: np.ndarray, rng: np.random.Generator) -> MotionSample:
    m = _zeros(t)
    p = 2 * np.pi * 0.4 * t
    _set(m, "left_hip", 0, -70 * np.clip(np.sin(p), 0, None))
    _set(m, "right_hip", 0, -70 * np.clip(-np.sin(p), 0, None))
    _arms_down(m, 20)
    return m


def jumps(t: np.ndarray, rng: np.random.Generator) -> MotionSample:
    m = _zeros(t)
    period = 1.2
    u = (t % period) / period
    air = (u > 0.35) & (u < 0.75)
    ua = (u - 0.35) / 0.4
    m.lift[:] = np.where(air, 4 * 0.25 * ua * (1 - ua), 0.0)
    bend = np.where(air, 15.0, 70.0 * np.sin(np.pi * np.clip(np.where(u <= 0.35, u / 0.35, (u - 0.75) / 0.25), 0, 1)))
    for side in ("left", "right"):
        _set(m, f"{side}_hip", 0, -bend)
        _set(m, f"{side}_knee", 0, 1.6 * bend)
        _set(m, f"{side}_ankle", 0, 0.6 * bend)
    _set(m, "spine1", 0, 0.4 * bend)
    _arms_down(m, 60)
    _set(m, "left_shoulder", 0, -bend)
    _set(m, "right_shoulder", 0, -bend)
    return m


def crouches(t: np.ndarray, rng: np.random.Generator) -> MotionSample:
    m = _zeros(t)
    d = 0.5 - 0.5 * np.cos(2 * np.pi * 0.3 * t)
    for side in ("left", "right"):  # a full squat: knees to about 150° (Hemmerich et al. 2006)
        _set(m, f"{side}_hip", 0, -115 * d)
        _set(m, f"{side}_knee", 0, 150 * d)
        _set(m, f"{side}_ankle", 0, 35 * d)
    _set(m, "spine1", 0, 25 * d)
    _arms_down(m, 80 - 70 * d)
    _set(m, "left_shoulder", 1, -60 * d)
    _set(m, "right_shoulder", 1, 60 * d)
    return m


def lunges(t: np.ndarray, rng: np.random.Generator) -> MotionSample:
    m = _zeros(t)
    p = 2 * np.pi * 0.25 * t
    d = 0.5 - 0.5 * np.cos(2 * p)
    front = np.sin(p) > 0
    for side, is_front in (("left", front), ("right", ~front)):
        _set(m, f"{side}_hip", 0, np.where(is_front, -75 * d, 15 * d))
        _set(m, f"{side}_knee", 0, np.where(is_front, 85 * d, 80 * d))
    _arms_down(m, 75)
    return m


def range_of_motion(t: np.ndarray, rng: np.random.Generator) -> MotionSample:
    m = _zeros(t)
    # the elbows to 145°, the forearms turned 80° either way, a knee flexed heel to buttock (130°)
    segments = [("spine1", 0, 40), ("spine2", 1, 25), ("left_elbow", 0, 145), ("right_elbow", 0, 145),
                ("left_elbow", 2, 80), ("right_elbow", 2, -80), ("left_knee", 0, 130), ("neck", 1, 45),
                ("left_shoulder", 0, -90),
                ("right_shoulder", 0, -90), ("right_knee", 0, 130), ("neck", 0, 30), ("spine1", 2, 20),
                ("left_hip", 2, 35), ("right_hip", 2, -35)]
    seg = 1.2
    k = (t // seg).astype(int) % len(segments)
    u = np.sin(np.pi * (t % seg) / seg) ** 2
    for i, (joint, axis, amp) in enumerate(segments):
        _set(m, joint, axis, np.where(k == i, amp * u, 0.0))
    _arms_down(m, 35)
    return m


def stairs(t: np.ndarray, rng: np.random.Generator) -> MotionSample:
    m = _zeros(t)
    speed, step = 0.7, 0.3
    s = _along_path(m, t, _loop(1.6, 0.9), speed)
    _gait(m, 2 * np.pi * s / 0.9, 40, 70, 20, 15)
    u = s / step
    n_steps = np.floor(u) + smootherstep(u - np.floor(u))  # each step rises smoothly over its stride
    up = np.minimum(n_steps, 5) - np.clip(n_steps - 8, 0, 5)
    m.ground[:] = 0.17 * up
    return m


JOINT_CENTRE_MOVEMENT_S = 13.0  # the joint-centre movement's length after the preamble


def joint_centres(t: np.ndarray, rng: np.random.Generator) -> MotionSample:
    """The body calibration's joint-centre movement (``docs/simulator.md#the-body-calibrations-joint-centre-movement``),
    :data:`JOINT_CENTRE_MOVEMENT_S` long, trunk upright and still: both arms sweep about the shoulder
    (flexion ±60° at 0.4 Hz, abduction 10–80° at 0.27 Hz) while the elbows flex 20–120° (0.35 Hz)
    and the forearms turn ±50° (0.55 Hz); the left leg sweeps about the hip (flexion 0–60° at
    0.5 Hz, abduction −10–40° at 0.33 Hz) with the knee flexing 0–70° (0.7 Hz) for 6 s, then the
    right leg. The two axes of a ball joint turn at incommensurate rates, so the limb sweeps a patch
    of the sphere about the joint's centre (a circle alone, a cone's path, lies on a whole family of
    spheres and leaves the centre free along the cone's axis)."""
    m = _zeros(t)
    arms = smootherstep(t / 1.0)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        _set(m, f"{side}_shoulder", 2, sign * (-45 + 35 * np.cos(2 * np.pi * 0.27 * t)) * arms - sign * 45 * (1 - arms))
        _set(m, f"{side}_shoulder", 0, sign * 60 * np.sin(2 * np.pi * 0.4 * t) * arms)
        _set(m, f"{side}_elbow", 0, (20 + 50 * (1 - np.cos(2 * np.pi * 0.35 * t))) * arms)
        _set(m, f"{side}_elbow", 2, sign * 50 * np.sin(2 * np.pi * 0.55 * t) * arms)
    for side, sign, start in (("left", 1.0, 0.5), ("right", -1.0, 6.5)):
        u = t - start
        on = smootherstep(u / 0.75) * smootherstep((6.0 - u) / 0.75)
        _set(m, f"{side}_hip", 0, -(30 + 30 * np.sin(2 * np.pi * 0.5 * u)) * on)
        _set(m, f"{side}_hip", 2, sign * (15 + 25 * np.cos(2 * np.pi * 0.33 * u)) * on)
        _set(m, f"{side}_knee", 0, 35 * (1 - np.cos(2 * np.pi * 0.7 * u)) * on)
    return m


ACTIVITIES: dict[str, Callable[[np.ndarray, np.random.Generator], MotionSample]] = {
    "walk_loop": walk_loop, "jog_circle": jog_circle, "arm_rotations": arm_rotations, "leg_raises": leg_raises,
    "jumps": jumps, "crouches": crouches, "lunges": lunges, "range_of_motion": range_of_motion, "stairs": stairs,
    "joint_centres": joint_centres,
}


def smootherstep(x: np.ndarray) -> np.ndarray:
    """Quintic 0 → 1 on [0, 1] with zero first and second derivatives at both ends (C²)."""
    x = np.clip(x, 0.0, 1.0)
    return x ** 3 * (x * (6 * x - 15) + 10)


def blend_weight(t: np.ndarray) -> np.ndarray:
    """Weight (T,) of the motion against the preamble at times ``t`` [s]."""
    return smootherstep((np.asarray(t) - BLEND_START_S) / BLEND_S)


def slerp_aa(aa_a: np.ndarray, aa_b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per-element SLERP of axis-angle rotations (..., 3) from ``aa_a`` to ``aa_b`` by ``w`` (broadcast
    over the leading axes)."""
    shape = np.broadcast_shapes(aa_a.shape, aa_b.shape)
    a = Rotation.from_rotvec(np.broadcast_to(aa_a, shape).reshape(-1, 3).copy())
    b = Rotation.from_rotvec(np.broadcast_to(aa_b, shape).reshape(-1, 3).copy())
    ww = np.broadcast_to(np.asarray(w, float).reshape(np.shape(w) + (1,) * (len(shape) - 1 - np.ndim(w))),
                         shape[:-1]).reshape(-1, 1).copy()
    return (a * Rotation.from_rotvec((a.inv() * b).as_rotvec() * ww)).as_rotvec().reshape(shape)


def preamble_euler(t: np.ndarray) -> np.ndarray:
    """Euler angles (T, 24, 3) [deg] of the preamble: T-pose, the clap at :data:`CLAP_S` (arms swing
    forward at constant speed, meet and rebound: a velocity reversal), T-pose again."""
    m = _zeros(t)
    u = np.abs(t - CLAP_S) / 0.5
    reach = np.where(u < 1, np.where(t <= CLAP_S, 1 - u, (1 - u) ** 2), 0.0)
    _set(m, "left_shoulder", 1, -78 * reach - 10 * reach ** 3)
    _set(m, "right_shoulder", 1, 78 * reach + 10 * reach ** 3)
    _set(m, "left_elbow", 1, -20 * reach)
    _set(m, "right_elbow", 1, 20 * reach)
    return m.euler_deg


def smooth_on_grid(fn: Callable[[np.ndarray], dict[str, np.ndarray]], t: np.ndarray, sigma_s: float,
                   hz: float = GRID_HZ) -> dict[str, np.ndarray]:
    """Low-passed, C² versions at times ``t`` [s] of the arrays (N, ...) that ``fn`` gives at N times:
    ``fn`` is evaluated on a fixed grid (multiples of 1/hz, so every query of the same function sees
    the same grid values), Gaussian-filtered along time with ``sigma_s`` [s] and interpolated by a
    cubic spline."""
    pad = 8 * sigma_s
    grid = np.arange(np.floor((t.min() - pad) * hz), np.ceil((t.max() + pad) * hz) + 1) / hz
    return {k: CubicSpline(grid, gaussian_filter1d(v, sigma_s * hz, axis=0, mode="nearest"), axis=0)(t)
            for k, v in fn(grid).items()}


def _smoothed(activity: Callable[[np.ndarray, np.random.Generator], MotionSample], tau: np.ndarray,
              rng: np.random.Generator) -> MotionSample:
    """``activity`` at times ``tau`` [s] (held at its start for tau < 0), clamped to the joint limits,
    then low-passed by :data:`SMOOTHING_S` and C² (:func:`smooth_on_grid`)."""
    def raw(grid: np.ndarray) -> dict[str, np.ndarray]:
        return vars(clamp_limits(activity(np.maximum(grid, 0.0), rng)))

    return MotionSample(**smooth_on_grid(raw, tau, SMOOTHING_S))


def sequence_motion(activity: str, t: np.ndarray, rng: np.random.Generator) -> MotionSample:
    """The motion sample of ``activity`` at times ``t`` [s], its time 0 at :data:`BLEND_START_S`; the
    subject's own joint offsets (a few degrees) are part of the activity."""
    if activity not in ACTIVITIES:
        raise ValueError(f"unknown activity {activity!r}; known: {sorted(ACTIVITIES)}")
    personal = rng.normal(0, 2.0, size=(1, NUM_JOINTS, 3))

    def with_offsets(tt: np.ndarray, r: np.random.Generator) -> MotionSample:
        m = ACTIVITIES[activity](tt, r)
        m.euler_deg = m.euler_deg + personal
        return m

    return _smoothed(with_offsets, np.asarray(t, float) - BLEND_START_S, rng)


def fade_in(t: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint rotations (T, 24, 3) axis-angle (root first) of a motion ``poses`` (T, 24, 3) at times
    ``t`` [s] faded in over the preamble (SLERP by :func:`blend_weight`), and that weight (T,)."""
    w = blend_weight(t)
    return slerp_aa(euler_xyz_to_aa(np.radians(preamble_euler(t))), poses, w), w


def foot_height(joints: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Lowest height (T,) [m] of the toes, heels, ankles and feet of posed bodies (joints (T, 24, 3),
    vertices (T, V, 3), y up)."""
    return np.concatenate([vertices[:, BODY25_VERTEX_IDS[-6:], 1], joints[:, [7, 8, 10, 11], 1]], axis=1).min(axis=1)


def clamp_limits(m: MotionSample) -> MotionSample:
    for name, lim in JOINT_LIMITS_DEG.items():
        for axis, (lo, hi) in enumerate(lim):
            m.euler_deg[:, JOINT[name], axis] = np.clip(m.euler_deg[:, JOINT[name], axis], lo, hi)
    other = [j for n, j in JOINT.items() if n not in JOINT_LIMITS_DEG and j > 0]
    m.euler_deg[:, other] = np.clip(m.euler_deg[:, other], -40, 40)
    return m


@dataclass
class MotionFrames:
    """What a motion source gives at times t, the preamble blended in: root orientation (T, 3) and body
    pose (T, 69) axis-angle; horizontal root offset ``xz`` (T, 2), extra height ``lift`` (T,) and
    ground height ``ground`` (T,) [m] for a body placed by foot contact; or, for a recorded motion,
    its root translation ``trans`` (T, 3) [m] relative to the start on the floor, weighted by
    ``w_trans`` (T,) against foot-contact placement (the preamble)."""

    poses_root: np.ndarray
    poses_body: np.ndarray
    xz: np.ndarray
    lift: np.ndarray
    ground: np.ndarray
    trans: np.ndarray | None = None
    w_trans: np.ndarray | None = None


@dataclass(frozen=True)
class ProceduralMotion:
    """One of :data:`ACTIVITIES` after the preamble; ``seed`` draws the subject's joint offsets."""

    activity: str
    seed: int

    def frames(self, t: np.ndarray) -> MotionFrames:
        t = np.asarray(t, float)
        act = sequence_motion(self.activity, t, np.random.default_rng(self.seed))
        body, root = to_smpl(act)
        n = len(t)
        poses, w = fade_in(t, np.concatenate([root[:, None], body.reshape(n, 23, 3)], axis=1))
        return MotionFrames(poses[:, 0], poses[:, 1:].reshape(n, 69), w[:, None] * act.xz, w * act.lift, w * act.ground)


def to_smpl(m: MotionSample) -> tuple[np.ndarray, np.ndarray]:
    """Body pose (T, 69) and root orientation (T, 3) axis-angle from a motion sample (knees and
    elbows from their anatomical angles, the other joints from their Euler angles)."""
    aa = euler_xyz_to_aa(np.radians(m.euler_deg))
    for name, r in ANATOMICAL.items():
        aa[:, JOINT[name]] = from_anatomical(np.radians(m.euler_deg[:, JOINT[name]]), r.axes)
    root = np.stack([np.zeros_like(m.yaw), m.yaw, np.zeros_like(m.yaw)], axis=1)
    return aa[:, 1:].reshape(len(aa), 69), root
