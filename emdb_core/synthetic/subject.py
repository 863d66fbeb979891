"""A simulated participant (body, shape, true skin-to-sensor offsets) and their motion as SMPL."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.openpose import BODY25_VERTEX_IDS
from emdb_core.geometry.rotations import random_rotation
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.synthetic.motion import sequence_motion, to_smpl


@dataclass
class Subject:
    """``v_offset`` (S+1, 3) [m] and ``Q_offset`` (S+1, 3, 3): true skin-to-sensor offsets in the
    anchor frames; the last row is the EM source strapped to the lower back."""

    name: str
    gender: str
    betas: np.ndarray
    model: BodyModel
    sensors: BodySensors
    v_offset: np.ndarray
    Q_offset: np.ndarray


def make_subject(name: str, gender: str, rng: np.random.Generator, model: BodyModel) -> Subject:
    """Random shape (|beta| <= 2) and offsets: 1.5-3 cm above the skin, up to 25 deg of strap twist."""
    sensors = BodySensors(model)
    n = len(sensors.anchors)
    v = np.zeros((n, 3))
    v[:, 2] = rng.uniform(0.015, 0.03, n)
    v[:, :2] = rng.normal(0, 0.005, (n, 2))
    Q = random_rotation(rng, np.radians(25), n)
    return Subject(name, gender, rng.normal(0, 0.8, 10).clip(-2, 2), model, sensors, v, Q)


@dataclass
class BodyTrack:
    """SMPL parameters at given times: poses_root (T, 3), poses_body (T, 69), trans (T, 3) [m]."""

    poses_root: np.ndarray
    poses_body: np.ndarray
    trans: np.ndarray


def body_track(subject: Subject, activity: str, t: np.ndarray, seed: int, origin_xz: np.ndarray,
               ground_y: float) -> BodyTrack:
    """Motion of ``activity`` at times ``t`` [s] starting at ``origin_xz`` on a ground at ``ground_y``;
    the root height keeps the lowest foot point on the ground (plus jump lift and stair height)."""
    m = sequence_motion(activity, t, np.random.default_rng(seed))
    body, root = to_smpl(m)
    out = numpy_forward(subject.model, root, body, np.zeros((len(t), 3)), subject.betas)
    foot = np.concatenate([out["vertices"][:, BODY25_VERTEX_IDS[-6:], 1], out["joints"][:, [7, 8, 10, 11], 1]], axis=1)
    y = ground_y + m.ground + m.lift - foot.min(axis=1)
    trans = np.stack([origin_xz[0] + m.xz[:, 0], y, origin_xz[1] + m.xz[:, 1]], axis=1)
    return BodyTrack(root, body, trans)
