"""Skin-to-sensor offsets (v_s, Q_s) from the 3 s body-calibration sequence (supplementary,
"Computing Skin-To-Sensor Offsets").

EM samples move into the studio frame through the tracked source tag and O_0; the registered body
gives each sensor's anchor frame (p̃, R̃); p^W = p̃ + R̃ v and R^W = R̃ Q. Both least-squares
problems have closed forms: v = mean_t R̃ᵀ(p^W - p̃) and Q = the rotation nearest to Σ_t R̃ᵀ R^W
(SVD). Frames whose residual exceeds ``outlier_factor`` times the median are dropped and the
solve repeated once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from emdb_core.io.artefacts import require
from emdb_core.sensors.body_sensors import BodySensors


@dataclass
class SkinOffsets:
    """``v`` (S, 3) [m] and ``Q`` (S, 3, 3) in the anchor frames; per-sensor residual RMS
    ``pos_rms_m`` (S,), ``rot_rms_deg`` (S,) and frames used ``n_frames`` (S,)."""

    sensor_names: list[str]
    v: np.ndarray
    Q: np.ndarray
    pos_rms_m: np.ndarray
    rot_rms_deg: np.ndarray
    n_frames: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        """Flat arrays for an ``.npz`` artefact (:meth:`from_arrays` reads them back)."""
        return {"v": self.v, "Q": self.Q, "sensor_names": np.asarray(self.sensor_names), "pos_rms_m": self.pos_rms_m,
                "rot_rms_deg": self.rot_rms_deg, "n_frames": np.asarray(self.n_frames)}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> SkinOffsets:
        require(a, ("v", "Q", "sensor_names", "pos_rms_m", "rot_rms_deg", "n_frames"))
        S = len(a["sensor_names"])
        if a["v"].shape != (S, 3) or a["Q"].shape != (S, 3, 3):
            raise ValueError(f"v {a['v'].shape} and Q {a['Q'].shape} must be ({S}, 3) and ({S}, 3, 3)")
        return cls([str(n) for n in a["sensor_names"]], a["v"], a["Q"], a["pos_rms_m"], a["rot_rms_deg"],
                   a["n_frames"])


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation (..., 3, 3) nearest to M in the Frobenius norm."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros_like(M)
    D[..., 0, 0], D[..., 1, 1], D[..., 2, 2] = 1.0, 1.0, d
    return U @ D @ Vt


def em_to_world(T_world_source: np.ndarray, p_em: np.ndarray, R_em: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """EM-local sensor poses (T, S, ...) to the world with source poses (T, 4, 4)."""
    U, q = T_world_source[:, None, :3, :3], T_world_source[:, None, :3, 3]
    return np.einsum("tsij,tsj->tsi", np.broadcast_to(U, R_em.shape), p_em) + q, U @ R_em


def solve_skin_offsets(sensors: BodySensors, poses_root: np.ndarray, poses_body: np.ndarray, trans: np.ndarray,
                       betas: np.ndarray, p_world: np.ndarray, R_world: np.ndarray,
                       frame_weights: np.ndarray | None = None, outlier_factor: float = 3.0) -> SkinOffsets:
    """Offsets of the S sensors given the registered body over T frames and world-frame sensor
    measurements ``p_world`` (T, S, 3), ``R_world`` (T, S, 3, 3) (NaN where missing), each frame
    weighted by ``frame_weights`` (T,) (default 1): the weighted mean and weighted rotation sum."""
    with torch.no_grad():
        p_a, R_a = sensors.anchor_frames(poses_root, poses_body, trans, betas)
    p_a, R_a = p_a.double().cpu().numpy()[:, :-1], R_a.double().cpu().numpy()[:, :-1]
    S = p_a.shape[1]
    fw = np.ones(len(p_a)) if frame_weights is None else np.asarray(frame_weights, float)
    v = np.zeros((S, 3))
    Q = np.tile(np.eye(3), (S, 1, 1))
    pos_rms, rot_rms, used = np.full(S, np.nan), np.full(S, np.nan), np.zeros(S, int)
    for s in range(S):
        ok = np.isfinite(p_world[:, s, 0]) & np.isfinite(R_world[:, s, 0, 0])
        if ok.sum() < 3:
            raise ValueError(f"sensor '{sensors.names[s]}' has {int(ok.sum())} usable calibration frames (need >= 3)")
        for _ in range(2):
            local_p = np.einsum("tji,tj->ti", R_a[ok, s], p_world[ok, s] - p_a[ok, s])
            local_R = np.swapaxes(R_a[ok, s], -1, -2) @ R_world[ok, s]
            w = fw[ok]
            v[s] = (w[:, None] * local_p).sum(axis=0) / w.sum()
            Q[s] = nearest_rotation((w[:, None, None] * local_R).sum(axis=0))
            err_p = np.linalg.norm(local_p - v[s], axis=1)
            err_r = np.degrees(np.arccos(np.clip((np.einsum("tij,ij->t", local_R, Q[s]) - 1) / 2, -1, 1)))
            keep = (err_p <= outlier_factor * np.median(err_p) + 1e-9) & (
                err_r <= outlier_factor * np.median(err_r) + 1e-9
            )
            idx = np.nonzero(ok)[0]
            ok = np.zeros_like(ok)
            ok[idx[keep]] = True
        pos_rms[s], rot_rms[s], used[s] = (
            np.sqrt(np.mean(err_p[keep] ** 2)),
            np.sqrt(np.mean(err_r[keep] ** 2)),
            keep.sum(),
        )
    return SkinOffsets(list(sensors.names), v, Q, pos_rms, rot_rms, used)
