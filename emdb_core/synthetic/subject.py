"""A simulated participant (body, shape, what SMPL cannot represent of them, true skin-to-sensor
offsets) and their motion as SMPL."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.geometry.rotations import random_rotation
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.synthetic.motion import MotionFrames, foot_height, smooth_on_grid
from emdb_core.synthetic.person import Person
from emdb_core.synthetic.profiles import NoiseProfile

BETA_LIMIT = 2.5


@dataclass
class Subject:
    """``v_offset`` (S+1, 3) [m] and ``Q_offset`` (S+1, 3, 3): true skin-to-sensor offsets in the
    SMPL anchor frames (the person's own skin surface included); the last row is the EM source
    strapped to the lower back. ``person``: what the body model cannot represent."""

    name: str
    gender: str
    betas: np.ndarray
    model: BodyModel
    sensors: BodySensors
    v_offset: np.ndarray
    Q_offset: np.ndarray
    person: Person


def make_subject(name: str, gender: str, rng: np.random.Generator, model: BodyModel, noise: NoiseProfile,
                 source_v_offset: np.ndarray, betas: np.ndarray | None = None) -> Subject:
    """Random shape unless ``betas`` are given, and offsets: 1.5-3 cm above the skin, up to 25 deg of
    strap twist; the source sits ``source_v_offset`` off its anchor, untwisted. The betas are drawn
    as real bodies spread: each shape direction is one population standard deviation per unit, so
    N(0, 1) per direction, cut at :data:`BETA_LIMIT` (99 % of people)."""
    sensors = BodySensors(model)
    n = len(sensors.anchors)
    v = np.zeros((n, 3))
    v[:, 2] = rng.uniform(0.015, 0.03, n)
    v[:, :2] = rng.normal(0, 0.005, (n, 2))
    Q = random_rotation(rng, np.radians(25), n)
    drawn = rng.normal(0, 1.0, 10).clip(-BETA_LIMIT, BETA_LIMIT)
    betas = drawn if betas is None else np.asarray(betas, float)[:10]
    v[-1], Q[-1] = source_v_offset, np.eye(3)
    person = Person.draw(model.rest_vertices(betas), model.smpl.lbs_weights.cpu().numpy(), noise, rng)
    v[:, 2] += person.surface_m[[a.anchor for a in sensors.anchors]]  # the sensors sit on the person's skin
    return Subject(name, gender, betas, model, sensors, v, Q, person)


@dataclass
class BodyTrack:
    """SMPL parameters at given times: poses_root (T, 3), poses_body (T, 69), trans (T, 3) [m]."""

    poses_root: np.ndarray
    poses_body: np.ndarray
    trans: np.ndarray


class MotionSource(Protocol):
    def frames(self, t: np.ndarray) -> MotionFrames: ...


CONTACT_HZ = 120.0  # grid of the foot-contact height
CONTACT_SMOOTHING_S = 0.08  # the root's height follows the supporting foot through this low-pass


def body_track(subject: Subject, motion: MotionSource, t: np.ndarray, origin_xz: np.ndarray,
               ground_y: float) -> BodyTrack:
    """``motion`` at times ``t`` [s] starting at ``origin_xz`` on a ground at ``ground_y``: the root
    height keeps the lowest foot point on the ground (plus jump lift and stair height), low-passed so
    that a change of the supporting point puts no kink into it; a recorded motion's own translation
    takes over as the preamble fades out."""
    t = np.asarray(t, float)
    m = motion.frames(t)

    def contact(grid: np.ndarray) -> dict[str, np.ndarray]:
        g = motion.frames(grid)
        out = numpy_forward(subject.model, g.poses_root, g.poses_body, np.zeros((len(grid), 3)), subject.betas)
        return {"y": foot_height(out["joints"], out["vertices"])}

    y = ground_y + m.ground + m.lift - smooth_on_grid(contact, t, CONTACT_SMOOTHING_S, CONTACT_HZ)["y"]
    trans = np.stack([origin_xz[0] + m.xz[:, 0], y, origin_xz[1] + m.xz[:, 1]], axis=1)
    if m.trans is not None:
        start = np.array([origin_xz[0], ground_y, origin_xz[1]])
        trans = (1 - m.w_trans)[:, None] * trans + m.w_trans[:, None] * (m.trans + start)
    return BodyTrack(m.poses_root, m.poses_body, trans)
