"""The evaluation protocols of ``docs/metrics.md`` on posed sequences, and the pooling into mean ± std.

- :func:`accuracy_metrics` (paper Table 1): MPJPE-PA, MPJAE-PA, jitter, root trajectory error; frame-invariant, so
  prediction and truth may live in different world frames (jitter in the prediction's world frame).
- :func:`camera_relative_metrics` (paper Table 3, EMDB1): both sides in camera coordinates.
- :func:`global_metrics` (EMDB2): both sides in their world frames; every metric aligns them.

Per-frame values are pooled over all frames of all sequences; per-sequence values (jitter, RTE of
a sequence, drift) are summarised over sequences.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from emdb_core.body.sequence import Posed
from emdb_core.evaluation import global_metrics as G
from emdb_core.evaluation import metrics as M
from emdb_core.io.emdb_pickle import EMDB_FPS


@dataclass
class SequenceMetrics:
    """``per_frame``: metric -> values pooled across sequences; ``per_sequence``: metric -> one value."""

    name: str
    per_frame: dict[str, np.ndarray] = field(default_factory=dict)
    per_sequence: dict[str, float] = field(default_factory=dict)


JITTERS = (("jitter_trans", M.jitter), ("jitter_no_trans", M.jitter_no_trans))


def jitters(pred: Posed, gt: Posed, fps: float = EMDB_FPS) -> dict[str, float]:
    """Both jitter conventions of the prediction and of the truth (``…_gt``) [10 m/s³]: with the
    translation (``jitter_trans``) and without (``jitter_no_trans``, the EMDB evaluation engine's)."""
    out = {}
    for key, fn in JITTERS:
        out[key], out[f"{key}_gt"] = fn(pred.joints, fps), fn(gt.joints, fps)
    return out


def accuracy_metrics(name: str, pred: Posed, gt: Posed, fps: float = EMDB_FPS) -> SequenceMetrics:
    """Paper Table 1 metrics of one sequence (frames already restricted to the good ones), and the
    root trajectory error after one rigid alignment of the whole trajectory (the paper's 5.1 cm of
    EMP against the studio, section "Global Trajectory Accuracy")."""
    return SequenceMetrics(name, {
        "mpjpe_pa_mm": M.mpjpe_pa_mm(pred.joints, gt.joints),
        "mpjae_pa_deg": M.mpjae_pa_deg(pred.rot_global, gt.rot_global, pred.joints, gt.joints),
        "root_error_mm": 1000 * G.root_trajectory_error_m(pred.joints[:, 0], gt.joints[:, 0]),
    }, jitters(pred, gt, fps))


def camera_relative_metrics(name: str, pred_cam: Posed, gt_cam: Posed, fps: float = EMDB_FPS) -> SequenceMetrics:
    """Paper Table 3 metrics of one sequence, both sides in camera coordinates."""
    p, g = pred_cam, gt_cam
    return SequenceMetrics(name, {
        "mpjpe_mm": M.mpjpe_mm(p.joints, g.joints),
        "mpjpe_pa_mm": M.mpjpe_pa_mm(p.joints, g.joints),
        "mve_mm": M.mve_mm(p.vertices, g.vertices, p.joints, g.joints),
        "mve_pa_mm": M.mve_pa_mm(p.vertices, g.vertices, p.joints, g.joints),
        "mpjae_deg": M.mpjae_deg(p.rot_global, g.rot_global),
        "mpjae_pa_deg": M.mpjae_pa_deg(p.rot_global, g.rot_global, p.joints, g.joints),
        "accel_m_s2": M.accel_error_m_s2(p.joints, g.joints, fps),
    }, jitters(p, g, fps))


def global_metrics(name: str, pred: Posed, gt: Posed, fps: float = EMDB_FPS) -> SequenceMetrics:
    """EMDB2 metrics of one sequence: the GLAMR windows and the 100-frame-chunk protocol, RTE, foot
    sliding, the rigidly aligned root-trajectory error and, where the truth returns to its start,
    the prediction's loop-closure drift."""
    per_frame = G.glamr_window_errors(pred.joints, gt.joints, pred.vertices, gt.vertices, fps)
    per_frame.update({
        "w_mpjpe100_mm": G.world_mpjpe100_mm(pred.joints, gt.joints, fit_frames=2),
        "wa_mpjpe100_mm": G.world_mpjpe100_mm(pred.joints, gt.joints, fit_frames=None),
        "rte_percent": G.rte_percent(pred.joints[:, 0], gt.joints[:, 0]),
        "root_error_mm": 1000 * G.root_trajectory_error_m(pred.joints[:, 0], gt.joints[:, 0]),
    })
    if pred.vertices.shape[1] > max(G.FOOT_VERTICES):
        per_frame["foot_sliding_mm"] = G.foot_sliding_mm(pred.vertices, gt.vertices)
    per_sequence = {"path_m": G.path_length_m(gt.joints[:, 0])}
    if G.is_loop(gt.joints[:, 0]):
        drift = G.loop_closure_drift(pred.joints[:, 0])
        per_sequence.update(drift_m=drift.drift_m, drift_percent=drift.percent)
    return SequenceMetrics(name, per_frame, per_sequence)


def pooled_percentile(results: list[SequenceMetrics], key: str, q: float) -> float:
    """The ``q``-th percentile of per-frame metric ``key`` over the pool of all frames (NaN-free)."""
    v = np.concatenate([np.atleast_1d(r.per_frame[key]) for r in results if key in r.per_frame] or [np.zeros(0)])
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if len(v) else float("nan")


def pooled(results: list[SequenceMetrics]) -> dict[str, tuple[float, float]]:
    """metric -> (mean, std): per-frame metrics over the pool of all frames, per-sequence metrics
    over the sequences."""
    out: dict[str, tuple[float, float]] = {}
    for attr in ("per_frame", "per_sequence"):
        keys = dict.fromkeys(k for r in results for k in getattr(r, attr))
        for k in keys:
            v = np.concatenate([np.atleast_1d(getattr(r, attr)[k]) for r in results if k in getattr(r, attr)])
            v = v[np.isfinite(v)]
            out[k] = (float(v.mean()), float(v.std())) if len(v) else (float("nan"), float("nan"))
    return out
