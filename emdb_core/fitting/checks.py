"""Health of one fit, checked before it flows on: finite and bounded parameters and energies,
the body near its depth points, the joints within their anatomical range.

Bounds were set on the capture bench (the demo capture: 4 sequences of 300 frames, every fit)
with wide margins, so that they pass every healthy fit and catch a diverged one:
- per-frame sum of the weighted terms, largest on the bench: stage 1 0.010, stage 2 and its
  ablations 2.4, stage 3 (E_reg) 0.057; bounds 10x that;
- frame-to-frame root step, largest 0.13 m (jogging); bound 0.5 m (15 m/s at 30 fps);
- per-frame median distance from the person's depth points to the nearest body vertex: 19-20 mm
  typical, 45 mm worst frame; bound 60 mm on 95 % of the frames with points;
- E_bp's box (:data:`~emdb_core.fitting.terms.JOINT_BOUNDS_RAD`) exceeded by more than 0.1 rad:
  at most one frame of 300 on the bench; bound 2 % of the frames.

Frames: a fit's own (``"em"`` or ``"world"``); the depth check needs a world-frame fit and the
depth points in that frame. Shapes as in :class:`~emdb_core.body.sequence.SmplSequence`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from emdb_core.body.sequence import SmplSequence
from emdb_core.body.skeleton import JOINT
from emdb_core.fitting.terms import JOINT_BOUNDS_RAD

FRAME_ENERGY_BOUND = {"stage1": 0.1, "stage2": 25.0, "stage3": 0.6}  # per-frame sum of the weighted terms
MAX_ROOT_STEP_M = 0.5
MAX_DEPTH_DISTANCE_M = 0.06
DEPTH_FRAME_SHARE = 0.95
JOINT_LIMIT_TOLERANCE_RAD = 0.1
MAX_VIOLATION_SHARE = 0.02


@dataclass(frozen=True)
class Check:
    """One check's outcome and the figures a person needs to judge it."""

    passed: bool
    figures: dict[str, float | int | str]


def finite_and_bounded(fit: SmplSequence, stage: str) -> Check:
    """Every parameter and energy finite, each frame's weighted energy within the ``stage``'s
    bound (stages without energies: smoothed fits), no root step beyond :data:`MAX_ROOT_STEP_M`."""
    arrays = [fit.poses_root, fit.poses_body, fit.trans, fit.betas, *fit.energies.values()]
    finite = all(bool(np.all(np.isfinite(a))) for a in arrays)
    step = np.linalg.norm(np.diff(fit.trans, axis=0), axis=1) if fit.n_frames > 1 else np.zeros(1)
    worst_step = float(np.nan_to_num(step, nan=np.inf).max())
    figures: dict[str, float | int | str] = {"finite": str(finite), "max_root_step_m": worst_step}
    ok = finite and worst_step <= MAX_ROOT_STEP_M
    if fit.energies:
        per_frame = np.nan_to_num(sum(fit.energies.values()), nan=np.inf)
        bound = FRAME_ENERGY_BOUND[stage]
        figures |= {"max_frame_energy": float(per_frame.max()), "frame_energy_bound": bound,
                    "frames_over_bound": int((per_frame > bound).sum())}
        ok = ok and bool(per_frame.max() <= bound)
    return Check(bool(ok), figures)


def joint_limit_excess_rad(poses_body: np.ndarray) -> np.ndarray:
    """(T, J) how far each bounded joint's axis-angle components leave E_bp's box [rad]
    (largest component; 0 inside), joints in :data:`JOINT_BOUNDS_RAD` order."""
    cols = []
    for name, bounds in JOINT_BOUNDS_RAD.items():
        x = poses_body[:, 3 * (JOINT[name] - 1): 3 * JOINT[name]]
        lo, hi = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
        cols.append(np.maximum(np.maximum(lo - x, x - hi), 0.0).max(axis=1))
    return np.stack(cols, axis=1)


def within_joint_limits(fit: SmplSequence) -> Check:
    """Frames with a joint beyond E_bp's box by more than :data:`JOINT_LIMIT_TOLERANCE_RAD`, at
    most :data:`MAX_VIOLATION_SHARE` of them."""
    excess = np.nan_to_num(joint_limit_excess_rad(fit.poses_body), nan=np.inf)
    frames = int((excess > JOINT_LIMIT_TOLERANCE_RAD).any(axis=1).sum())
    per_joint = {
        f"violations_{n}": int(c) for n, c in zip(JOINT_BOUNDS_RAD, (excess > JOINT_LIMIT_TOLERANCE_RAD).sum(0))
    }
    return Check(frames <= MAX_VIOLATION_SHARE * fit.n_frames,
                 {"frames_violating": frames, "max_excess_rad": float(excess.max()), **per_joint})


def depth_distances_m(vertices_world: np.ndarray, points_world: np.ndarray, n_points: np.ndarray) -> np.ndarray:
    """(T,) per frame the median distance [m] from its first ``n_points[t]`` depth points (T, N, 3)
    to the nearest body vertex (T, V, 3), both in the world frame; NaN for frames without points."""
    out = np.full(len(vertices_world), np.nan)
    for t, (verts, pts, n) in enumerate(zip(vertices_world, points_world, n_points)):
        if n > 0 and np.all(np.isfinite(verts)):
            out[t] = float(np.median(cKDTree(verts).query(pts[:n])[0]))
        elif n > 0:
            out[t] = np.inf
    return out


def near_depth_points(distances_m: np.ndarray) -> Check:
    """At least :data:`DEPTH_FRAME_SHARE` of the frames with depth points have their median point
    within :data:`MAX_DEPTH_DISTANCE_M` of the body (``distances_m`` from :func:`depth_distances_m`)."""
    seen = distances_m[~np.isnan(distances_m)]
    if not len(seen):
        return Check(True, {"frames_with_points": 0})
    share = float((seen <= MAX_DEPTH_DISTANCE_M).mean())
    finite = seen[np.isfinite(seen)]
    return Check(share >= DEPTH_FRAME_SHARE, {
        "frames_with_points": int(len(seen)), "share_within_bound": share, "bound_mm": 1000 * MAX_DEPTH_DISTANCE_M,
        "median_distance_mm": 1000 * float(np.median(finite)) if len(finite) else float("inf"),
        "worst_frame_mm": 1000 * float(seen.max())})
