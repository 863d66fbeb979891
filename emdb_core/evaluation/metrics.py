"""Pose metrics of ``metrics.md``, vectorised over frames. Inputs in metres and rotation matrices,
outputs per frame in the unit named by the function (mm, deg); jitter per sequence.

Shapes: joints (T, 24, 3), vertices (T, V, 3), global joint rotations (T, 24, 3, 3).
"""

from __future__ import annotations

import numpy as np

from emdb_core.geometry.alignment import apply_similarity, umeyama
from emdb_core.geometry.rotations import geodesic_deg

MPJAE_JOINTS = (0, 1, 2, 4, 5, 16, 17, 18, 19)  # pelvis, hips, knees, shoulders, elbows
JITTER_ZEROED_JOINTS = (0, 7, 8, 10, 11, 20, 21, 22, 23)


def pelvis_align(points: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """``points`` (T, N, 3) minus the midpoint of the hips (joints 1 and 2) of ``joints``."""
    return points - 0.5 * (joints[:, 1:2] + joints[:, 2:3])


def procrustes(pred_joints: np.ndarray, gt_joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame similarity (s (T,), R (T, 3, 3), t (T, 3)) mapping predicted joints onto the truth."""
    return umeyama(pred_joints, gt_joints, scale=True)


def mpjpe_mm(pred_joints: np.ndarray, gt_joints: np.ndarray) -> np.ndarray:
    """Per-frame mean joint error after pelvis alignment (T,) [mm]."""
    d = pelvis_align(pred_joints, pred_joints) - pelvis_align(gt_joints, gt_joints)
    return 1000 * np.linalg.norm(d, axis=-1).mean(-1)


def mpjpe_pa_mm(pred_joints: np.ndarray, gt_joints: np.ndarray) -> np.ndarray:
    """Per-frame mean joint error after per-frame Procrustes with scale (T,) [mm]."""
    s, R, t = procrustes(pred_joints, gt_joints)
    return 1000 * np.linalg.norm(apply_similarity(s, R, t, pred_joints) - gt_joints, axis=-1).mean(-1)


def mpjae_deg(pred_rot: np.ndarray, gt_rot: np.ndarray, align_R: np.ndarray | None = None) -> np.ndarray:
    """Per-frame mean geodesic angle of the global rotations of :data:`MPJAE_JOINTS` (T,) [deg];
    ``align_R`` (T, 3, 3) left-multiplies the prediction first (the PA variant)."""
    j = list(MPJAE_JOINTS)
    pred = pred_rot[:, j] if align_R is None else align_R[:, None] @ pred_rot[:, j]
    return geodesic_deg(pred, gt_rot[:, j]).mean(-1)


def mpjae_pa_deg(pred_rot: np.ndarray, gt_rot: np.ndarray, pred_joints: np.ndarray, gt_joints: np.ndarray) -> np.ndarray:
    """MPJAE after the frame's joint Procrustes rotation (T,) [deg]."""
    return mpjae_deg(pred_rot, gt_rot, procrustes(pred_joints, gt_joints)[1])


def jitter(joints: np.ndarray, fps: float = 30.0) -> float:
    """Mean third-difference magnitude × fps³ over joints and frames, /10 [10 m/s³], with
    :data:`JITTER_ZEROED_JOINTS` set to zero (kept in the mean)."""
    x = np.array(joints, dtype=float, copy=True)
    x[:, list(JITTER_ZEROED_JOINTS)] = 0.0
    jerk = x[3:] - 3 * x[2:-1] + 3 * x[1:-2] - x[:-3]
    return float(np.linalg.norm(jerk, axis=-1).mean() * fps ** 3 / 10.0)


def root_trajectory_error_m(pred_root: np.ndarray, gt_root: np.ndarray) -> np.ndarray:
    """Per-frame root distance (T,) [m] after one rigid alignment (no scale) of the trajectory."""
    s, R, t = umeyama(pred_root, gt_root, scale=False)
    return np.linalg.norm(apply_similarity(s, R, t, pred_root) - gt_root, axis=-1)
