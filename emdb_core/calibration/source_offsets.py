"""The EM source offset O_0 (tag on the source -> EM origin) and the per-sensor tag offsets O_s,
solved jointly from a hand-held recording of tagged sensors (supplementary, "EM and MVS Alignment").

With sigma(q, U, t, R) = (U R t + q, U R): the EM origin is sigma(tag_0, O_0); a sensor measured
in EM-local space moves to the world as p^W = U0' p^E + q0', R^W = U0' R^E; its tag is predicted
as sigma(p^W, R^W, O_s) and compared with the tracked tag. Rotations are rotation vectors; the
loss is robust (soft-L1); rotation residuals are Frobenius differences scaled by ``rot_weight_m``
metres per unit so that positions and rotations weigh alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from emdb_core.geometry.rotations import aa_to_matrix


@dataclass
class SourceOffsets:
    """``R_source`` (3, 3), ``t_source`` (3,) [m]: O_0. ``R_tags`` (S, 3, 3), ``t_tags`` (S, 3):
    O_s. Residuals over the ``n_obs`` observations used: RMS and median position [m] and rotation
    [deg] errors (the RMS includes the outliers the robust loss discounts), per-sensor median."""

    R_source: np.ndarray
    t_source: np.ndarray
    R_tags: np.ndarray
    t_tags: np.ndarray
    pos_rms_m: float
    rot_rms_deg: float
    pos_median_m: float
    rot_median_deg: float
    n_obs: int
    per_sensor_pos_median_m: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        """Flat arrays for an ``.npz`` artefact (:meth:`from_arrays` reads them back)."""
        return {
            "R_source": self.R_source,
            "t_source": self.t_source,
            "R_tags": self.R_tags,
            "t_tags": self.t_tags,
            "stats": np.array([self.pos_rms_m, self.rot_rms_deg, self.pos_median_m, self.rot_median_deg, self.n_obs]),
            "per_sensor_pos_median_m": self.per_sensor_pos_median_m,
        }

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> SourceOffsets:
        st = a["stats"]
        return cls(a["R_source"], a["t_source"], a["R_tags"], a["t_tags"], float(st[0]), float(st[1]), float(st[2]),
                   float(st[3]), int(st[4]), a["per_sensor_pos_median_m"])

    def source_pose(self, T_world_tag0: np.ndarray) -> np.ndarray:
        """EM origin poses (..., 4, 4) in the world from tracked source-tag poses (..., 4, 4)."""
        M = np.eye(4)
        M[:3, :3] = self.R_source
        M[:3, 3] = self.R_source @ self.t_source
        return T_world_tag0 @ M


def _predict(x: np.ndarray, U0: np.ndarray, q0: np.ndarray, R_E: np.ndarray, p_E: np.ndarray, s_idx: np.ndarray):
    R0, t0 = aa_to_matrix(x[:3]), x[3:6]
    rest = x[6:].reshape(-1, 6)
    Rs, ts = aa_to_matrix(rest[:, :3]), rest[:, 3:]
    U0d = U0 @ R0
    q0d = U0d @ t0 + q0
    R_W = U0d @ R_E
    p_W = np.einsum("nij,nj->ni", U0d, p_E) + q0d
    R_hat = R_W @ Rs[s_idx]
    p_hat = np.einsum("nij,nj->ni", R_hat, ts[s_idx]) + p_W
    return p_hat, R_hat


def solve_source_offsets(T_world_tags: np.ndarray, p_em: np.ndarray, R_em: np.ndarray,
                         tag_weights: np.ndarray | None = None, rot_weight_m: float = 0.05) -> SourceOffsets:
    """Solve O_0 and O_s.

    ``T_world_tags`` (T, S+1, 4, 4): tracked tags, index 0 the source's, NaN where unseen;
    ``p_em`` (T, S, 3), ``R_em`` (T, S, 3, 3): EM-local sensor measurements at the same frames
    (NaN where missing); ``tag_weights`` (T, S+1): trust in each tag pose (default 1); an
    observation weighs the product of its two tags' weights."""
    T, n_tags = T_world_tags.shape[:2]
    S = n_tags - 1
    seen = np.isfinite(T_world_tags[..., 0, 0])
    ok = seen[:, :1] & seen[:, 1:] & np.isfinite(p_em[..., 0]) & np.isfinite(R_em[..., 0, 0])
    ti, si = np.nonzero(ok)
    if len(ti) < 6 * (S + 1):
        raise ValueError(f"only {len(ti)} frames with both the source tag and a sensor tag seen; need >= {6 * (S + 1)}")
    U0, q0 = T_world_tags[ti, 0, :3, :3], T_world_tags[ti, 0, :3, 3]
    Us, qs = T_world_tags[ti, si + 1, :3, :3], T_world_tags[ti, si + 1, :3, 3]
    R_E, p_E = R_em[ti, si], p_em[ti, si]
    w = np.ones((T, n_tags)) if tag_weights is None else np.asarray(tag_weights, float)
    w_obs = np.sqrt(w[ti, 0] * w[ti, si + 1])[:, None]

    def residual(x: np.ndarray) -> np.ndarray:
        p_hat, R_hat = _predict(x, U0, q0, R_E, p_E, si)
        return np.concatenate([(w_obs * (p_hat - qs)).ravel(),
                               rot_weight_m * (w_obs[:, :, None] * (R_hat - Us)).ravel()])

    x0 = np.zeros(6 * (S + 1))
    sol = least_squares(residual, x0, loss="soft_l1", f_scale=0.01, method="trf", x_scale="jac", ftol=1e-12,
                        xtol=1e-12, gtol=1e-12, max_nfev=200)
    p_hat, R_hat = _predict(sol.x, U0, q0, R_E, p_E, si)
    pos_err = np.linalg.norm(p_hat - qs, axis=1)
    rot_err = np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", R_hat, Us) - 1) / 2, -1, 1)))
    rest = sol.x[6:].reshape(-1, 6)
    per_sensor = np.array([np.median(pos_err[si == s]) if np.any(si == s) else np.nan for s in range(S)])
    return SourceOffsets(aa_to_matrix(sol.x[:3]), sol.x[3:6], aa_to_matrix(rest[:, :3]), rest[:, 3:],
                         float(np.sqrt(np.mean(pos_err ** 2))), float(np.sqrt(np.mean(rot_err ** 2))),
                         float(np.median(pos_err)), float(np.median(rot_err)), int(len(ti)), per_sensor)
