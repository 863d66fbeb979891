"""Global (world-trajectory) metrics of ``docs/metrics.md``, vectorised within each window or chunk.

Inputs in metres, world frame of each side (prediction and ground truth need not share one: every
metric aligns them first). Shapes: joints (T, 24, 3), vertices (T, V, 3), roots (T, 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emdb_core.evaluation.metrics import acceleration_m_s2
from emdb_core.geometry.alignment import apply_similarity, umeyama
from emdb_core.io.emdb_pickle import EMDB_FPS

GLAMR_WINDOW_FRAMES = 300  # 10 s at 30 fps
CHUNK_FRAMES = 100
FOOT_VERTICES = (3216, 3387, 6617, 6787)  # SMPL heel and toe vertices, left then right
CONTACT_M = 0.01
LOOP_CLOSED_M = 0.5  # a reference trajectory that travels LOOP_MIN_PATH_M and ends this close to its start
LOOP_MIN_PATH_M = 1.0  # is a loop


def _starts(n: int, size: int) -> range:
    return range(0, n, size)


def glamr_window_errors(pred_joints: np.ndarray, gt_joints: np.ndarray, pred_verts: np.ndarray, gt_verts: np.ndarray,
                        fps: float = EMDB_FPS, window: int = GLAMR_WINDOW_FRAMES) -> dict[str, np.ndarray]:
    """GLAMR protocol: windows of ``window`` frames, each prediction rigidly aligned (no scale) to the
    truth on the joints of the window's first frame. Per frame: ``g_mpjpe_mm`` (T,), ``g_mve_mm`` (T,);
    ``g_accel_m_s2`` (T - 2 per window,): mean joint acceleration difference inside each window."""
    out: dict[str, list[np.ndarray]] = {"g_mpjpe_mm": [], "g_mve_mm": [], "g_accel_m_s2": []}
    for s in _starts(len(gt_joints), window):
        w = slice(s, s + window)
        sc, R, t = umeyama(pred_joints[s], gt_joints[s], scale=False)
        pj, pv = apply_similarity(sc, R, t, pred_joints[w]), apply_similarity(sc, R, t, pred_verts[w])
        out["g_mpjpe_mm"].append(1000 * np.linalg.norm(pj - gt_joints[w], axis=-1).mean(-1))
        out["g_mve_mm"].append(1000 * np.linalg.norm(pv - gt_verts[w], axis=-1).mean(-1))
        if len(pj) >= 3:
            out["g_accel_m_s2"].append(np.linalg.norm(acceleration_m_s2(pj, fps) - acceleration_m_s2(gt_joints[w], fps),
                                                      axis=-1).mean(-1))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}


def world_mpjpe100_mm(pred_joints: np.ndarray, gt_joints: np.ndarray, chunk: int = CHUNK_FRAMES,
                      fit_frames: int | None = 2) -> np.ndarray:
    """Per-frame joint error (T,) [mm] in chunks ``range(0, T, chunk)``, each aligned by one
    similarity transform (Umeyama with scale) fitted on all joints of the chunk's first
    ``fit_frames`` frames: 2 gives W-MPJPE100, None (the whole chunk) gives WA-MPJPE100."""
    errors = []
    for s in _starts(len(gt_joints), chunk):
        p, g = pred_joints[s:s + chunk], gt_joints[s:s + chunk]
        n = len(p) if fit_frames is None else min(fit_frames, len(p))
        sc, R, t = umeyama(p[:n].reshape(-1, 3), g[:n].reshape(-1, 3), scale=True)
        errors.append(
            1000 * np.linalg.norm(apply_similarity(sc, R, t, p.reshape(-1, 3)).reshape(p.shape) - g, axis=-1).mean(-1)
        )
    return np.concatenate(errors) if errors else np.zeros(0)


def path_length_m(root: np.ndarray, stride: int = 1) -> float:
    """Sum of the displacements of a trajectory (T, 3) [m] between samples ``stride`` frames apart
    (and the last frame); a stride of about a second keeps per-frame noise from adding length."""
    idx = np.unique(np.r_[np.arange(0, len(root), stride), len(root) - 1]) if len(root) else np.zeros(0, int)
    return float(np.linalg.norm(np.diff(root[idx], axis=0), axis=-1).sum())


def root_trajectory_error_m(pred_root: np.ndarray, gt_root: np.ndarray) -> np.ndarray:
    """Per-frame root distance (T,) [m] after one rigid alignment (no scale) of the whole trajectory."""
    s, R, t = umeyama(pred_root, gt_root, scale=False)
    return np.linalg.norm(apply_similarity(s, R, t, pred_root) - gt_root, axis=-1)


def rte_percent(pred_root: np.ndarray, gt_root: np.ndarray) -> np.ndarray:
    """Per-frame root translation error (T,) [%]: :func:`root_trajectory_error_m` divided by the
    ground truth's path length, × 100."""
    return 100 * root_trajectory_error_m(pred_root, gt_root) / max(path_length_m(gt_root), 1e-9)


def foot_sliding_mm(pred_verts: np.ndarray, gt_verts: np.ndarray, vertex_ids: tuple[int, ...] = FOOT_VERTICES,
                    contact_m: float = CONTACT_M) -> np.ndarray:
    """Predicted frame-to-frame displacement [mm] of each foot vertex on the frames where the same
    ground-truth vertex moves less than ``contact_m``; one value per (frame, vertex) in contact."""
    ids = list(vertex_ids)
    d_gt = np.linalg.norm(np.diff(gt_verts[:, ids], axis=0), axis=-1)
    d_pred = np.linalg.norm(np.diff(pred_verts[:, ids], axis=0), axis=-1)
    return 1000 * d_pred[d_gt < contact_m]


@dataclass
class LoopDrift:
    """Distance between a trajectory's first and last root position ``drift_m`` [m], the path
    length ``path_m`` [m] and their ratio ``percent``."""

    drift_m: float
    path_m: float
    percent: float


def is_loop(root: np.ndarray) -> bool:
    """Whether a (reference) trajectory (T, 3) returns to its start after travelling."""
    return bool(np.linalg.norm(root[-1] - root[0]) < LOOP_CLOSED_M and path_length_m(root) >= LOOP_MIN_PATH_M)


def loop_closure_drift(root: np.ndarray) -> LoopDrift:
    """Drift of a sequence (T, 3) that returns to its start."""
    drift, path = float(np.linalg.norm(root[-1] - root[0])), path_length_m(root)
    return LoopDrift(drift, path, 100 * drift / max(path, 1e-9))
