"""Batched least-squares alignment of point sets (Umeyama): rotation, translation and optional
scale mapping ``src`` onto ``dst``, vectorised over leading batch dimensions."""

from __future__ import annotations

import numpy as np


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
            scale: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """s (...,), R (..., 3, 3) with det +1, t (..., 3) minimising Σ_n w_n ||s R src_n + t - dst_n||²
    for point sets (..., N, 3); ``weights`` (..., N) default 1 (a batch with all-zero weights gets
    the identity)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    w = np.ones(src.shape[:-1]) if weights is None else np.asarray(weights, float)
    wsum = w.sum(-1, keepdims=True)
    wn = w / np.where(wsum > 0, wsum, 1.0)
    mu_s = np.einsum("...n,...nc->...c", wn, src)
    mu_d = np.einsum("...n,...nc->...c", wn, dst)
    xs, xd = src - mu_s[..., None, :], dst - mu_d[..., None, :]
    cov = np.einsum("...n,...ni,...nj->...ij", wn, xd, xs)
    U, S, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.ones(S.shape)
    D[..., -1] = d
    R = U @ (D[..., :, None] * Vt)
    var_s = np.einsum("...n,...nc->...", wn, xs ** 2)
    s = (S * D).sum(-1) / np.where(var_s > 0, var_s, 1.0) if scale else np.ones(var_s.shape)
    t = mu_d - s[..., None] * np.einsum("...ij,...j->...i", R, mu_s)
    empty = wsum[..., 0] <= 0
    if np.any(empty):
        R[empty], t[empty], s[empty] = np.eye(3), 0.0, 1.0
    return s, R, t


def apply_similarity(s: np.ndarray, R: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """s R x + t for points (..., N, 3) and transforms of shape (...,), (..., 3, 3), (..., 3)."""
    return s[..., None, None] * np.einsum("...ij,...nj->...ni", R, x) + t[..., None, :]
