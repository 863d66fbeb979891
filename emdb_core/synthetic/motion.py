"""Procedural SMPL motion at arbitrary times: an activity library echoing EMDB's sequence tables.

Every sequence starts with a T-pose facing the camera (+z), claps near the start (hands meet with a
velocity reversal, a wrist acceleration spike), then performs its activity. Joint angles are
intrinsic XYZ Euler angles per joint, clamped to :data:`JOINT_LIMITS_DEG`, then axis-angle.
Root translation is horizontal here; the simulator sets the height from foot contact.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from emdb_core.body.skeleton import JOINT, NUM_JOINTS
from emdb_core.geometry.rotations import euler_xyz_to_aa

T_POSE_S = 0.8
CLAP_S = 1.6
ACTIVITY_START_S = 2.6

# (min, max) per Euler axis, degrees; joints not listed: +-40.
JOINT_LIMITS_DEG = {
    "left_hip": ((-120, 40), (-40, 40), (-20, 60)), "right_hip": ((-120, 40), (-40, 40), (-60, 20)),
    "left_knee": ((0, 140), (-5, 5), (-5, 5)), "right_knee": ((0, 140), (-5, 5), (-5, 5)),
    "left_ankle": ((-40, 40), (-20, 20), (-20, 20)), "right_ankle": ((-40, 40), (-20, 20), (-20, 20)),
    "left_shoulder": ((-120, 120), (-120, 40), (-100, 60)), "right_shoulder": ((-120, 120), (-40, 120), (-60, 100)),
    "left_elbow": ((-20, 20), (-150, 0), (-10, 10)), "right_elbow": ((-20, 20), (0, 150), (-10, 10)),
    "spine1": ((-30, 50), (-30, 30), (-25, 25)), "spine2": ((-20, 30), (-25, 25), (-20, 20)),
    "spine3": ((-20, 30), (-25, 25), (-20, 20)), "neck": ((-40, 40), (-50, 50), (-30, 30)),
}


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
    _set(m, "left_elbow", 1, -elbow)
    _set(m, "right_elbow", 1, elbow)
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
    m = _zeros(t)
    s = _along_path(m, t, _loop(1.5, 1.5), 2.0)
    phase = 2 * np.pi * s / 2.0
    _gait(m, phase, 40, 95, 45, 80)
    m.lift[:] = 0.04 * np.abs(np.sin(phase))
    _set(m, "spine1", 0, 8)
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
    for side in ("left", "right"):
        _set(m, f"{side}_hip", 0, -100 * d)
        _set(m, f"{side}_knee", 0, 120 * d)
        _set(m, f"{side}_ankle", 0, 30 * d)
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
    segments = [("spine1", 0, 40), ("spine2", 1, 25), ("neck", 1, 45), ("neck", 0, 30), ("left_shoulder", 0, -90),
                ("right_shoulder", 0, -90), ("left_elbow", 1, -120), ("right_elbow", 1, 120), ("spine1", 2, 20),
                ("left_hip", 2, 35), ("right_hip", 2, -35)]
    seg = 1.5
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
    n_steps = np.floor(s / step)
    up = np.minimum(n_steps, 5) - np.clip(n_steps - 8, 0, 5)
    m.ground[:] = 0.17 * up
    return m


ACTIVITIES: dict[str, Callable[[np.ndarray, np.random.Generator], MotionSample]] = {
    "walk_loop": walk_loop, "jog_circle": jog_circle, "arm_rotations": arm_rotations, "leg_raises": leg_raises,
    "jumps": jumps, "crouches": crouches, "lunges": lunges, "range_of_motion": range_of_motion, "stairs": stairs,
}


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def sequence_motion(activity: str, t: np.ndarray, rng: np.random.Generator) -> MotionSample:
    """T-pose, clap at :data:`CLAP_S`, then ``activity`` from :data:`ACTIVITY_START_S` (times in s)."""
    if activity not in ACTIVITIES:
        raise ValueError(f"unknown activity {activity!r}; known: {sorted(ACTIVITIES)}")
    act = ACTIVITIES[activity](np.maximum(t - ACTIVITY_START_S, 0.0), rng)
    w_act = _smoothstep((t - (ACTIVITY_START_S - 0.5)) / 0.5)
    m = _zeros(t)
    # clap: arms swing forward at constant speed, meet at CLAP_S and rebound (a velocity reversal)
    u = np.abs(t - CLAP_S) / 0.5
    reach = np.where(u < 1, np.where(t <= CLAP_S, 1 - u, (1 - u) ** 2), 0.0)
    _set(m, "left_shoulder", 1, -78 * reach - 10 * reach ** 3)
    _set(m, "right_shoulder", 1, 78 * reach + 10 * reach ** 3)
    _set(m, "left_elbow", 1, -20 * reach)
    _set(m, "right_elbow", 1, 20 * reach)
    m.euler_deg = (1 - w_act)[:, None, None] * m.euler_deg + w_act[:, None, None] * act.euler_deg
    m.yaw = w_act * act.yaw
    m.xz = act.xz
    m.lift = w_act * act.lift
    m.ground = act.ground
    # subject-specific variation: slight extra joint offsets
    m.euler_deg += rng.normal(0, 2.0, size=(1, NUM_JOINTS, 3)) * (t > ACTIVITY_START_S)[:, None, None]
    return clamp_limits(m)


def clamp_limits(m: MotionSample) -> MotionSample:
    for name, lim in JOINT_LIMITS_DEG.items():
        for axis, (lo, hi) in enumerate(lim):
            m.euler_deg[:, JOINT[name], axis] = np.clip(m.euler_deg[:, JOINT[name], axis], lo, hi)
    other = [j for n, j in JOINT.items() if n not in JOINT_LIMITS_DEG and j > 0]
    m.euler_deg[:, other] = np.clip(m.euler_deg[:, other], -40, 40)
    return m


def to_smpl(m: MotionSample) -> tuple[np.ndarray, np.ndarray]:
    """Body pose (T, 69) and root orientation (T, 3) axis-angle from a motion sample."""
    aa = euler_xyz_to_aa(np.radians(m.euler_deg))
    root = np.stack([np.zeros_like(m.yaw), m.yaw, np.zeros_like(m.yaw)], axis=1)
    return aa[:, 1:].reshape(len(aa), 69), root
