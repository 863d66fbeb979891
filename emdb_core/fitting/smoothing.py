"""Light temporal smoothing of SMPL parameters (supplementary "Stage 3 Smoothing").

Savitzky-Golay (window 7, order 2) along time on the translation directly, and on the four
quaternion coordinates of the root and every body joint after making their signs continuous;
the quaternions are renormalised and converted back to axis-angle.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.signal import savgol_filter

from emdb_core.body.sequence import SmplSequence
from emdb_core.geometry.rotations import (
    aa_to_matrix,
    continuous_quaternions,
    matrix_to_aa,
    matrix_to_quat_wxyz,
    quat_wxyz_to_matrix,
)


def smooth_rotations(aa: np.ndarray, window: int = 7, order: int = 2) -> np.ndarray:
    """Smoothed axis-angle rotations (T, J, 3) [rad] via their sign-continuous quaternions."""
    q = continuous_quaternions(matrix_to_quat_wxyz(aa_to_matrix(aa)))
    q = savgol_filter(q, window, order, axis=0)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return matrix_to_aa(quat_wxyz_to_matrix(q))


def smooth_fit(fit: SmplSequence, window: int = 7, order: int = 2) -> SmplSequence:
    """``fit`` with translation, root and body rotations smoothed; energies are dropped (they
    described the unsmoothed parameters)."""
    T = fit.n_frames
    if T < window:
        raise ValueError(f"cannot smooth {T} frames with a Savitzky-Golay window of {window}")
    rot = np.concatenate([fit.poses_root[:, None], fit.poses_body.reshape(T, 23, 3)], axis=1)
    rot = smooth_rotations(rot, window, order)
    trans = savgol_filter(fit.trans, window, order, axis=0)
    return replace(fit, poses_root=rot[:, 0], poses_body=rot[:, 1:].reshape(T, 69), trans=trans, energies={},
                   stats={"window": window, "order": order})
