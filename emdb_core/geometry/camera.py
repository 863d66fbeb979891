"""Pinhole cameras. Camera frame is OpenCV's (x right, y down, z forward) unless named ``_gl``
(ARKit/OpenGL: x right, y up, looking down -z). ``T_cam_world`` maps world points into the camera."""

from __future__ import annotations

import numpy as np

from emdb_core.geometry.rotations import matrix_to_aa

GL_FROM_CV = np.diag([1.0, -1.0, -1.0])


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3x3 intrinsics matrix K."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", R, t)
    out[..., 3, 3] = 1.0
    return out


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotations (..., 3, 3) and translations (..., 3) into (..., 4, 4)."""
    R = np.asarray(R, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def transform(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Points (..., N, 3) moved by rigid transforms (..., 4, 4) (e.g. ``T_cam_world``: world -> camera)."""
    return p @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def project(K: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    """Project camera-frame points (..., 3) to pixels (..., 2); pixel centres at integer coordinates.
    Depths below 1 µm are clipped there (points behind the camera land far off the image)."""
    z = np.clip(p_cam[..., 2:3], 1e-6, None)
    uv = p_cam[..., :2] / z
    return uv * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])


def pixel_rays(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Camera-frame directions (..., 3) through pixels (u, v) (...,), scaled to depth z = 1."""
    u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)


def unproject(K: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) at depth ``z`` [m] (...,) behind pixels (u, v) (...,)."""
    return pixel_rays(K, u, v) * np.asarray(z, np.float64)[..., None]


def reroot(R: np.ndarray, t: np.ndarray, R_root: np.ndarray, trans: np.ndarray,
           j0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SMPL root parameters of bodies moved by the rigid transforms x -> R x + t ((T, 3, 3), (T, 3)):
    root orientations ``R_root`` (T, 3, 3) and translations ``trans`` (T, 3) [m] become axis-angle
    roots (T, 3) and translations (T, 3). SMPL turns the root about the rest pelvis ``j0`` (T, 3)
    or (3,), J_0(β), not the origin, so the translation absorbs R (j0 + trans) + t − j0."""
    root = matrix_to_aa(R @ R_root)
    return root, np.einsum("tij,tj->ti", R, j0 + trans) + t - j0


def cv_to_gl_pose(T_world_cam_cv: np.ndarray) -> np.ndarray:
    """Camera-to-world pose of an OpenCV camera -> the same camera's ARKit/OpenGL pose."""
    T = np.array(T_world_cam_cv, dtype=np.float64, copy=True)
    T[..., :3, :3] = T[..., :3, :3] @ GL_FROM_CV
    return T


def gl_to_cv_pose(T_world_cam_gl: np.ndarray) -> np.ndarray:
    """ARKit/OpenGL camera-to-world pose -> OpenCV camera-to-world pose (same centre)."""
    return cv_to_gl_pose(T_world_cam_gl)
