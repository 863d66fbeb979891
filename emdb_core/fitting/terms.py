"""The energy terms of EMP stages 1 and 2 (paper eqs. 1-4), per frame, in torch.

Units: positions [m], rotations as matrices, poses axis-angle [rad], keypoints [px]. Every term
returns one value per frame (T,) so callers can sum, weigh or report per frame.
"""

from __future__ import annotations

import numpy as np
import torch
from smplx.lbs import batch_rodrigues

from emdb_core.body.joint_ranges import JOINT_RANGES
from emdb_core.geometry.robust import geman_mcclure

# E_bp's ranges: the anatomical angles of the knees and elbows (flexion, floating, axial) as
# indices into the body pose (69,), the anatomical bases (J, 3, 3) and the bounds (J, 3) [rad]
BOUND_INDEX = torch.tensor([r.index for r in JOINT_RANGES])
BOUND_AXES = torch.tensor(np.stack([r.axes for r in JOINT_RANGES]))
BOUND_LO = torch.tensor(np.stack([r.bounds_rad[:, 0] for r in JOINT_RANGES]))
BOUND_HI = torch.tensor(np.stack([r.bounds_rad[:, 1] for r in JOINT_RANGES]))


def e_rec(p_virtual: torch.Tensor, R_virtual: torch.Tensor, p_meas: torch.Tensor, R_meas: torch.Tensor,
          valid: torch.Tensor, lambda_p: float = 1.0, lambda_r: float = 1.0) -> torch.Tensor:
    """Eq. 1: Σ_s λ_p ||p_s - p_s^v||² + λ_r ||R_s - R_s^v||²_F over the valid sensors; (T,).
    Shapes: p (T, S, 3) [m], R (T, S, 3, 3), valid (T, S) bool; measurements finite where valid."""
    w = valid.to(p_virtual.dtype)
    pos = (p_meas - p_virtual).square().sum(-1)
    rot = (R_meas - R_virtual).square().sum((-1, -2))
    return ((lambda_p * pos + lambda_r * rot) * w).sum(-1)


def anatomical_angles(poses_body: torch.Tensor) -> torch.Tensor:
    """(T, J, 3) flexion, floating and axial angles [rad] of the joints of
    :data:`~emdb_core.body.joint_ranges.JOINT_RANGES` in body poses (T, 69) (the torch twin of
    :func:`emdb_core.body.joint_ranges.anatomical_angles`)."""
    T = len(poses_body)
    cols = BOUND_INDEX.to(poses_body.device)[:, None] + torch.arange(3, device=poses_body.device)
    R = batch_rodrigues(poses_body[:, cols].reshape(-1, 3)).reshape(T, -1, 3, 3)
    A = BOUND_AXES.to(R)
    M = A.transpose(-1, -2) @ R @ A
    eps = 1e-7  # asin's derivative is infinite at ±1 (a floating angle of ±90°, far outside every range)
    return torch.stack([torch.atan2(M[..., 2, 1], M[..., 1, 1]), torch.asin((-M[..., 0, 1]).clamp(-1 + eps, 1 - eps)),
                        torch.atan2(M[..., 0, 2], M[..., 0, 0])], dim=-1)


def e_bp(poses_body: torch.Tensor) -> torch.Tensor:
    """Joint-angle plausibility (T,): squared excess [rad²] of the anatomical angles over the human
    ranges of :data:`~emdb_core.body.joint_ranges.JOINT_RANGES`, zero inside them."""
    x = anatomical_angles(poses_body)
    lo, hi = BOUND_LO.to(x), BOUND_HI.to(x)
    return (torch.relu(lo - x).square() + torch.relu(x - hi).square()).sum((-1, -2))


def project_points(K: torch.Tensor, T_cam_world: torch.Tensor, X_world: torch.Tensor) -> torch.Tensor:
    """Pixels (T, N, 2) of world points (T, N, 3) through K (3, 3) and extrinsics (T, 4, 4)."""
    X_cam = torch.einsum("tij,tnj->tni", T_cam_world[:, :3, :3], X_world) + T_cam_world[:, None, :3, 3]
    x = torch.einsum("ij,tnj->tni", K, X_cam)
    return x[..., :2] / x[..., 2:3].clamp_min(1e-6)


def e_2d(x_proj: torch.Tensor, keypoints: torch.Tensor, tau: float, sigma: float, pixel_scale: float) -> torch.Tensor:
    """Eq. 2: Σ_i 1[c_i ≥ τ] ρ(x̂_i - x_i); (T,). ``x_proj`` (T, 25, 2) and ``keypoints`` (T, 25, 3)
    (x, y, confidence) in pixels; residuals are multiplied by ``pixel_scale`` first (into the unit
    of ``sigma``)."""
    use = (keypoints[..., 2] >= tau).to(x_proj.dtype)
    sq = ((x_proj - keypoints[..., :2]) * pixel_scale).square().sum(-1)
    return (geman_mcclure(sq, sigma) * use).sum(-1)


def e_prior(poses_body: torch.Tensor, poses_body_s1: torch.Tensor) -> torch.Tensor:
    """Eq. 3: ||θ_b^S1 - θ_b||² [rad²]; (T,)."""
    return (poses_body - poses_body_s1).square().sum(-1)


def e_pcl(sq_dist: torch.Tensor, n_points: torch.Tensor) -> torch.Tensor:
    """Eq. 4: mean over the first ``n_points[t]`` of squared point-to-mesh distances (T, N) [m²];
    (T,), zero for frames without points."""
    N = sq_dist.shape[1]
    mask = torch.arange(N, device=sq_dist.device)[None] < n_points[:, None]
    return (sq_dist * mask).sum(-1) / n_points.clamp_min(1).to(sq_dist.dtype)
