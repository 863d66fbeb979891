"""Functional joint centres and bone lengths from the body calibration's EM log.

During the joint-centre movement the trunk stays still and each limb turns about its joints. The EM
source is strapped to the pelvis, so in the source's frame (EM-local) every point of the trunk
stands still: a hip's and a shoulder's centre are the fixed points that the thigh's and the upper
arm's sensors circle (sphere fitting, linear least squares in the centre and the radius). The knee's
and the elbow's centres are points fixed in the shank's and the forearm's sensor frames at a
constant distance from the hip's and the shoulder's centres: with the distal sensor's pose
``(R, p)`` and the proximal centre ``c``, ``|p − R d − c| = L`` in every sample, again linear in the
knee's offset ``d`` and ``L² − |d|²`` (the "pivot" fit); ``L`` is the femur's or the humerus's length.

Only sensor positions in the trunk's frame and the distal sensor's orientation enter: a thigh's or
upper arm's sensor turns up to 5° on its bone with the muscle under it (soft tissue, and the
skinning of the body model), which through the 25 cm to the next joint would move a centre read in
its frame by 2 cm. The lengths (pelvis between the hips, shoulders between their centres, femurs
and humeri) are free of any pose, skin offset or world frame. Their uncertainty is a block jackknife
over time, which keeps the errors that are correlated in time (soft tissue, field distortion along
the path) that a per-sample residual would average away. Positions in metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from emdb_core.body.skeleton import JOINT
from emdb_core.io.em_log import EMLog
from emdb_core.io.errors import InputFileError
from emdb_core.sync.resample import resample_to_frames

SIDES = ("left", "right")
SOURCE = "source"  # the EM source's own frame (the pelvis's): the identity in the EM-local frame
# a trunk joint: (the trunk segment's frame, the limb's sensor that circles the joint in it); the
# shoulders are read in the upper back's frame, so a sway of the spine does not move them
PIVOTS: dict[str, tuple[str, str]] = {f"{side}_{joint}": (frame, f"{side}_{sensor}") for side in SIDES
                                      for joint, frame, sensor in (("hip", SOURCE, "upper_leg"),
                                                                   ("shoulder", "back", "upper_arm"))}
# a limb's distal joint: (its proximal joint, the sensor on the segment below it)
DISTAL: dict[str, tuple[str, str]] = {f"{side}_{joint}": (f"{side}_{parent}", f"{side}_{sensor}") for side in SIDES
                                      for joint, parent, sensor in (("knee", "hip", "lower_leg"),
                                                                    ("elbow", "shoulder", "wrist"))}
# bone: its two SMPL joints
BONES: dict[str, tuple[str, str]] = {
    "pelvis": ("left_hip", "right_hip"), "shoulders": ("left_shoulder", "right_shoulder"),
    **{f"{side}_femur": (f"{side}_hip", f"{side}_knee") for side in SIDES},
    **{f"{side}_humerus": (f"{side}_shoulder", f"{side}_elbow") for side in SIDES},
}
# A direction of a linear fit whose singular value is below this share of the largest is not fixed
# by the motion (a hinge's axis: every point on it keeps its distance from the proximal centre);
# the solution is then the shortest bone along it, the point on the axis nearest that centre.
HINGE_SHARE = 0.005
JACKKNIFE_BLOCKS = 10
# The tracker's field distortion is static in space (1 cm of the hardware's accuracy, 3-D): each
# centre errs by about its per-axis share along the bone, in every stretch of time alike, so no
# jackknife over time sees it; it is added to each length's σ.
STATIC_SIGMA_M = 0.01 / np.sqrt(3)
MIN_SAMPLES = 200  # 3.3 s at the tracker's 60 Hz


@dataclass(frozen=True)
class BoneLengths:
    """Functional bone lengths: ``names`` (B,) of :data:`BONES`, ``length_m`` (B,) and their 1-σ
    ``sigma_m`` (B,) [m]; ``joints`` (B, 2) SMPL joint indices."""

    names: tuple[str, ...]
    length_m: np.ndarray
    sigma_m: np.ndarray
    joints: np.ndarray

    def model_lengths(self, rest_joints: np.ndarray) -> np.ndarray:
        """The same bones' lengths (B,) [m] between the rest joints (24, 3) of a body model."""
        return np.linalg.norm(rest_joints[self.joints[:, 0]] - rest_joints[self.joints[:, 1]], axis=1)


def _solve(A: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares of ``A x = y`` over the directions the data fix, and those it leaves free (k, n)."""
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    fixed = s >= HINGE_SHARE * s[0]
    return Vt[fixed].T @ ((U[:, fixed].T @ y) / s[fixed]), Vt[~fixed]


def sphere_centre(p: np.ndarray) -> np.ndarray:
    """The centre (3,) [m] of the sphere through the points ``p`` (T, 3): ``|q|² = 2 qᵀc + r² − |c|²``
    with ``q`` the points about their mean (for the conditioning)."""
    mean = p.mean(0)
    q = p - mean
    x, *_ = np.linalg.lstsq(np.concatenate([2 * q, np.ones((len(q), 1))], axis=1), (q ** 2).sum(1), rcond=None)
    return x[:3] + mean


def pivot_length(c: np.ndarray, R: np.ndarray, p: np.ndarray) -> float:
    """The constant distance [m] of a point ``d`` fixed in the frames ``(R (T, 3, 3), p (T, 3))`` from
    ``c`` (3,): ``|x|² = 2 (Rᵀx)ᵀ d + L² − |d|²`` with ``x = p − c``; along a free direction the
    shortest ``L``."""
    x = p - c
    z, free = _solve(np.concatenate([2 * np.einsum("tji,tj->ti", R, x), np.ones((len(x), 1))], axis=1),
                     (x ** 2).sum(1))
    for v in free:  # minimise L² = e + |d|² along v
        z = z - (v[3] + 2 * z[:3] @ v[:3]) / (2 * v[:3] @ v[:3]) * v
    return float(np.sqrt(max(z[3] + z[:3] @ z[:3], 0.0)))


def _lengths(p: np.ndarray, R: np.ndarray, valid: np.ndarray, names: list[str]) -> dict[str, float]:
    """The bones of :data:`BONES` whose sensors are in ``names``, from poses ``p`` (T, S, 3), ``R``
    (T, S, 3, 3) in the source's frame and ``valid`` (T, S)."""
    col = {n: i for i, n in enumerate(names)}

    def in_frame(frame: str, sensor: str) -> tuple[np.ndarray, np.ndarray]:
        """``sensor``'s poses (n, 3, 3), (n, 3) in ``frame``'s, over the samples that have both."""
        if frame == SOURCE:
            ok = valid[:, col[sensor]]
            return R[ok, col[sensor]], p[ok, col[sensor]]
        ok = valid[:, col[sensor]] & valid[:, col[frame]]
        R_f = R[ok, col[frame]]
        return (np.einsum("tji,tjk->tik", R_f, R[ok, col[sensor]]),
                np.einsum("tji,tj->ti", R_f, p[ok, col[sensor]] - p[ok, col[frame]]))

    centre = {j: (frame, sphere_centre(in_frame(frame, s)[1])) for j, (frame, s) in PIVOTS.items()
              if s in col and (frame == SOURCE or frame in col)}
    length = {}
    for joint, (parent, sensor) in DISTAL.items():
        if parent in centre and sensor in col:
            frame, c = centre[parent]
            length[joint] = pivot_length(c, *in_frame(frame, sensor))
    out = {}
    for bone, (j0, j1) in BONES.items():
        if j0 in centre and j1 in centre:
            out[bone] = float(np.linalg.norm(centre[j0][1] - centre[j1][1]))
        elif j1 in length:
            out[bone] = length[j1]
    return out


def bone_lengths(log: EMLog, path: Path, blocks: int = JACKKNIFE_BLOCKS) -> BoneLengths:
    """The functional bone lengths of one calibration EM log read from ``path`` (every sample of it,
    resampled to its own rate), each with its block-jackknife σ over ``blocks`` contiguous stretches
    of time and :data:`STATIC_SIGMA_M`."""
    dt = float(np.median(np.diff(np.unique(log.timestamp_s))))
    grid = np.arange(log.timestamp_s.min(), log.timestamp_s.max(), dt)
    if len(grid) < MIN_SAMPLES:
        raise InputFileError(path, f"holds {len(grid)} samples, fewer than the {MIN_SAMPLES} that the "
                                   "joint-centre movement needs", "timestamp_s")
    em = resample_to_frames(log, 0.0, grid, max_gap_s=1.5 * dt)
    names = list(log.sensor_names)

    def lengths(keep: np.ndarray) -> dict[str, float]:
        return _lengths(em.p[keep], em.R[keep], em.valid[keep], names)

    full = lengths(np.ones(len(grid), bool))
    block = np.arange(len(grid)) * blocks // len(grid)
    leave_out = [lengths(block != k) for k in range(blocks)]
    bones = tuple(full)
    sigma = [np.sqrt((blocks - 1) * np.var([lo[b] for lo in leave_out]) + STATIC_SIGMA_M ** 2) for b in bones]
    return BoneLengths(bones, np.array([full[b] for b in bones]), np.array(sigma),
                       np.array([[JOINT[BONES[b][0]], JOINT[BONES[b][1]]] for b in bones]))
