"""Camera-relative and accuracy pose metrics of ``docs/metrics.md``, vectorised over frames. Inputs in
metres and rotation matrices, outputs per frame in the unit named by the function (mm, deg, m/s²);
jitter per sequence, in both conventions (:func:`jitter`, :func:`jitter_no_trans`). Global
(trajectory) metrics live in :mod:`global_metrics`.

Shapes: joints (T, 24, 3), vertices (T, V, 3), global joint rotations (T, 24, 3, 3).
"""

from __future__ import annotations

import numpy as np

from emdb_core.geometry.alignment import apply_similarity, umeyama
from emdb_core.geometry.rotations import geodesic_deg
from emdb_core.io.emdb_pickle import EMDB_FPS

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


def mve_mm(pred_verts: np.ndarray, gt_verts: np.ndarray, pred_joints: np.ndarray, gt_joints: np.ndarray) -> np.ndarray:
    """Per-frame mean vertex error after pelvis alignment (each by its own joints) (T,) [mm]."""
    d = pelvis_align(pred_verts, pred_joints) - pelvis_align(gt_verts, gt_joints)
    return 1000 * np.linalg.norm(d, axis=-1).mean(-1)


def mve_pa_mm(
    pred_verts: np.ndarray, gt_verts: np.ndarray, pred_joints: np.ndarray, gt_joints: np.ndarray
) -> np.ndarray:
    """Per-frame mean vertex error after the Procrustes transform fitted on the joints (T,) [mm]."""
    s, R, t = procrustes(pred_joints, gt_joints)
    return 1000 * np.linalg.norm(apply_similarity(s, R, t, pred_verts) - gt_verts, axis=-1).mean(-1)


def acceleration_m_s2(x: np.ndarray, fps: float = EMDB_FPS) -> np.ndarray:
    """Second difference × fps² of positions (T, ..., 3) [m] -> (T-2, ..., 3) [m/s²]; entry k is
    centred on frame k+1."""
    return (x[2:] - 2 * x[1:-1] + x[:-2]) * fps ** 2


def accel_error_m_s2(pred_joints: np.ndarray, gt_joints: np.ndarray, fps: float = EMDB_FPS) -> np.ndarray:
    """Per-frame mean over joints of ||a_pred - a_gt|| of the pelvis-aligned joints (T-2,) [m/s²]."""
    p, g = pelvis_align(pred_joints, pred_joints), pelvis_align(gt_joints, gt_joints)
    return np.linalg.norm(acceleration_m_s2(p, fps) - acceleration_m_s2(g, fps), axis=-1).mean(-1)


def mpjae_deg(pred_rot: np.ndarray, gt_rot: np.ndarray, align_R: np.ndarray | None = None) -> np.ndarray:
    """Per-frame mean geodesic angle of the global rotations of :data:`MPJAE_JOINTS` (T,) [deg];
    ``align_R`` (T, 3, 3) left-multiplies the prediction first (the PA variant)."""
    j = list(MPJAE_JOINTS)
    pred = pred_rot[:, j] if align_R is None else align_R[:, None] @ pred_rot[:, j]
    return geodesic_deg(pred, gt_rot[:, j]).mean(-1)


def mpjae_pa_deg(
    pred_rot: np.ndarray, gt_rot: np.ndarray, pred_joints: np.ndarray, gt_joints: np.ndarray
) -> np.ndarray:
    """MPJAE after the frame's joint Procrustes rotation (T,) [deg]."""
    return mpjae_deg(pred_rot, gt_rot, procrustes(pred_joints, gt_joints)[1])


def jitter_per_frame(joints: np.ndarray, fps: float = EMDB_FPS) -> np.ndarray:
    """Third-difference magnitude × fps³ averaged over the joints, /10, for each window of four
    frames (T-3,) [10 m/s³], with :data:`JITTER_ZEROED_JOINTS` set to zero (kept in the mean), of
    the positions (T, J, 3) as given."""
    x = np.array(joints, dtype=float, copy=True)
    x[:, list(JITTER_ZEROED_JOINTS)] = 0.0
    jerk = x[3:] - 3 * x[2:-1] + 3 * x[1:-2] - x[:-3]
    return np.linalg.norm(jerk, axis=-1).mean(-1) * fps ** 3 / 10.0


def jitter(joints: np.ndarray, fps: float = EMDB_FPS) -> float:
    """Mean of :func:`jitter_per_frame` [10 m/s³], of the positions as given: world joints with
    the translation, as WHAM, TRAM and GVHMR score EMDB2."""
    return float(jitter_per_frame(joints, fps).mean())


def jitter_no_trans(joints: np.ndarray, fps: float = EMDB_FPS) -> float:
    """:func:`jitter` with the SMPL translation zeroed, as the public EMDB evaluation engine scores
    (``ignore_smpl_trans=True``): root orientation and body pose only. SMPL puts the pelvis at
    J_0(β) + trans, so with β fixed over the sequence this is the jitter of the pelvis-relative
    joints (T, 24, 3), in whichever frame they are given (world or camera)."""
    return jitter(joints - joints[:, :1], fps)
