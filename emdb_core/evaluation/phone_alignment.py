"""Phone-pose accuracy against an Apriltag on the phone (supplementary, "Camera Trajectory").

Unknowns: the rigid transform T^{i->W} from the phone's ARKit frame into the studio world, and the
constant offset (t^o, R^o) from the phone to its tag, with sigma(p, R, t^o, R^o) = (R R^o t^o + p,
R R^o). Minimised: Σ_t ||p̂_t - q_t||² + ||R̂_t - U_t||²_F over the frames where the tag is seen,
optionally plus Σ_t ||T^{i->W} r^i_t - r^W_t||² for an SMPL root trajectory (supplementary, "SMPL
Root Trajectory"). Both terms weigh as in the paper (metres and Frobenius units, weight 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from emdb_core.geometry.alignment import umeyama
from emdb_core.geometry.camera import rigid
from emdb_core.geometry.rotations import aa_to_matrix, geodesic_deg, matrix_to_aa


@dataclass
class PhoneAlignment:
    """``T_world_arkit`` (4, 4); ``R_offset`` (3, 3), ``t_offset`` (3,) [m] phone->tag; per observed
    frame ``pos_err_m`` (N,) and ``rot_err_deg`` (N,) of the predicted tag; ``root_err_m`` (M,) of
    the aligned SMPL root when a root trajectory was given (else empty); ``frames`` (N,) used."""

    T_world_arkit: np.ndarray
    R_offset: np.ndarray
    t_offset: np.ndarray
    pos_err_m: np.ndarray
    rot_err_deg: np.ndarray
    root_err_m: np.ndarray
    frames: np.ndarray


def _unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return aa_to_matrix(x[:3]), x[3:6], aa_to_matrix(x[6:9]), x[9:12]


def _predict(x: np.ndarray, T_arkit_phone: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R_iw, t_iw, R_o, t_o = _unpack(x)
    R_w = R_iw @ T_arkit_phone[:, :3, :3]
    p_w = T_arkit_phone[:, :3, 3] @ R_iw.T + t_iw
    R_hat = R_w @ R_o
    return np.einsum("nij,j->ni", R_hat, t_o) + p_w, R_hat


def align_phone_to_tag(T_arkit_phone: np.ndarray, T_world_tag: np.ndarray, root_arkit: np.ndarray | None = None,
                       root_world: np.ndarray | None = None) -> PhoneAlignment:
    """Solve the alignment from phone poses ``T_arkit_phone`` (T, 4, 4) and tracked tag poses
    ``T_world_tag`` (T, 4, 4), NaN where unseen; ``root_arkit``/``root_world`` (M, 3) optional
    matching SMPL root positions in the two frames."""
    seen = np.isfinite(T_world_tag[:, 0, 0]) & np.isfinite(T_arkit_phone[:, 0, 0])
    frames = np.nonzero(seen)[0]
    if len(frames) < 3:
        raise ValueError(f"the tag is seen on {len(frames)} frames with a phone pose; need >= 3")
    P, Q = T_arkit_phone[frames], T_world_tag[frames]
    with_root = root_arkit is not None and root_world is not None and len(root_arkit) > 0
    s, R0, t0 = umeyama(P[:, :3, 3], Q[:, :3, 3], scale=False)
    x0 = np.concatenate([matrix_to_aa(R0), t0, np.zeros(6)])

    def residual(x: np.ndarray) -> np.ndarray:
        p_hat, R_hat = _predict(x, P)
        res = [(p_hat - Q[:, :3, 3]).ravel(), (R_hat - Q[:, :3, :3]).ravel()]
        if with_root:
            R_iw, t_iw = aa_to_matrix(x[:3]), x[3:6]
            res.append((root_arkit @ R_iw.T + t_iw - root_world).ravel())
        return np.concatenate(res)

    sol = least_squares(residual, x0, method="trf", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=500)
    R_iw, t_iw, R_o, t_o = _unpack(sol.x)
    p_hat, R_hat = _predict(sol.x, P)
    root_err = (np.linalg.norm(root_arkit @ R_iw.T + t_iw - root_world, axis=-1) if with_root else np.zeros(0))
    return PhoneAlignment(rigid(R_iw, t_iw), R_o, t_o, np.linalg.norm(p_hat - Q[:, :3, 3], axis=-1),
                          geodesic_deg(R_hat, Q[:, :3, :3]), root_err, frames)
