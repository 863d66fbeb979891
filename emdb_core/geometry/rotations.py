"""Rotation conversions.

Conventions: quaternions are scalar-first ``(w, x, y, z)`` everywhere in this project (the EM log
schema included); scipy's scalar-last order is converted at this boundary only.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def aa_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Axis-angle (..., 3) [rad] -> rotation matrices (..., 3, 3)."""
    aa = np.asarray(aa, dtype=np.float64)
    return Rotation.from_rotvec(aa.reshape(-1, 3)).as_matrix().reshape(*aa.shape[:-1], 3, 3)


def matrix_to_aa(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> axis-angle (..., 3) [rad]."""
    R = np.asarray(R, dtype=np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(*R.shape[:-2], 3)


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), scalar first, w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()[:, [3, 0, 1, 2]]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(*R.shape[:-2], 4)


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4), scalar first (normalised here) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    return Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]]).as_matrix().reshape(*q.shape[:-1], 3, 3)


def euler_xyz_to_aa(angles: np.ndarray) -> np.ndarray:
    """Intrinsic x-y-z Euler angles (..., 3) [rad] -> axis-angle (..., 3)."""
    angles = np.asarray(angles, dtype=np.float64)
    return Rotation.from_euler("XYZ", angles.reshape(-1, 3)).as_rotvec().reshape(angles.shape)


def random_rotation(rng: np.random.Generator, max_angle_rad: float, size: int | None = None) -> np.ndarray:
    """Rotation matrices about uniformly random axes with angles uniform in [0, max_angle_rad]."""
    n = 1 if size is None else size
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    R = aa_to_matrix(axis * rng.uniform(0.0, max_angle_rad, size=(n, 1)))
    return R[0] if size is None else R


def geodesic_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle |log(R_a R_b^T)| in degrees, (...), computed stably in float64 as
    atan2(2 sin θ, 2 cos θ) from the skew part and the trace of M = R_a R_b^T: identical rotations
    give exactly 0 (arccos of the trace has a floor of ~0.02° in float32 and loses precision near
    0 and 180°)."""
    M = np.einsum("...ij,...kj->...ik", np.asarray(R_a, np.float64), np.asarray(R_b, np.float64))
    skew = np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], axis=-1)
    return np.degrees(np.arctan2(np.linalg.norm(skew, axis=-1), np.trace(M, axis1=-2, axis2=-1) - 1.0))


Y_UP = np.array([0.0, 1.0, 0.0])
Y_UP.setflags(write=False)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = Y_UP) -> np.ndarray:
    """Camera-to-world rotation (3, 3) of an OpenCV camera (x right, y down, z forward) at ``eye``
    looking at ``target``."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """Flip signs along axis 0 so consecutive quaternions (T, ..., 4) have a positive dot product."""
    q = q.copy()
    for t in range(1, len(q)):
        flip = np.sum(q[t] * q[t - 1], axis=-1) < 0
        q[t][flip] *= -1
    return q
