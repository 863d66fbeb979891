"""Linear (DLT) triangulation of points seen by several calibrated cameras."""

from __future__ import annotations

import numpy as np


def projection_matrix(K: np.ndarray, T_cam_world: np.ndarray) -> np.ndarray:
    """3x4 P = K [R | t]."""
    return K @ T_cam_world[:3]


def triangulate(P: np.ndarray, uv: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted DLT: ``P`` (C, 3, 4) cameras, ``uv`` (C, N, 2) pixels, ``weights`` (C, N) (0 = not
    seen). Returns points (N, 3), NaN where fewer than two views see a point, and the number of
    views (N,)."""
    C, N = weights.shape
    out = np.full((N, 3), np.nan)
    n_views = (weights > 0).sum(axis=0)
    for i in np.nonzero(n_views >= 2)[0]:
        rows = []
        for c in np.nonzero(weights[:, i] > 0)[0]:
            u, v = uv[c, i]
            rows += [weights[c, i] * (u * P[c, 2] - P[c, 0]), weights[c, i] * (v * P[c, 2] - P[c, 1])]
        _, _, Vt = np.linalg.svd(np.asarray(rows))
        X = Vt[-1]
        out[i] = X[:3] / X[3]
    return out, n_views
