"""The error model the fit checks' bounds come from (``docs/checks.md`` derives each): the EM
sensors' and the skin's per-frame errors, the paper's joint-angle errors of stages 1 and 2, and the
depth points' errors; per-frame energy bounds of stages 1, 2 and 3 at :data:`QUANTILE`.

- **E_rec per frame** (stage 1's energy, stage 2's E*_rec): each sensor's residual is the EM
  hardware's error (the paper: 1 cm and 2-3°) and the skin's motion under the strap. With Gaussian
  errors per axis, Σ_s ‖Δp_s‖² and Σ_s ‖ΔR_s‖²_F ≈ Σ_s 2θ_s² are scaled χ² with 3S degrees of
  freedom; :func:`e_rec_bound` is both at their QUANTILE point (a union bound, so the sum exceeds it
  with probability below 1 - QUANTILE), with the weights of E_rec. The fit absorbs part of each
  error, so a healthy fit sits below it; a limb folded the wrong way is orders above.
- **Stage 2's frame energy**: E_2D's ceiling (Geman-McClure is bounded by σ² per keypoint), E*_rec's
  bound, E_prior at stage 1's joint-angle error tail (the paper's stage 1 MPJAE, mean + 2 SD, on
  every body joint) and E_pcl at the depth error model (:func:`stage2_frame_bound`).
- **Stage 3's E_reg**: the pose may move from stage 2's by stage 2's own joint-angle error tail
  (the paper's stage 2 MPJAE, mean + 2 SD) and the translation by :data:`STAGE3_TRANS_M`.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

QUANTILE = 0.999
MAX_SENSORS = 12
EM_POSITION_RMS_M = 0.01  # the paper's EM sensors: "1 cm positional and 2-3 degrees angular error"
EM_ANGLE_RMS_DEG = 3.0
SKIN_POSITION_RMS_M = 0.005  # strapped sensors move on the skin (soft-tissue artefact of shank and forearm)
SKIN_ANGLE_RMS_DEG = 2.0
# the paper's Table 1, MPJAE-PA mean and SD [deg]: a fit's joint-angle error
STAGE1_ANGLE_ERROR_DEG = (10.9, 3.1)
STAGE2_ANGLE_ERROR_DEG = (10.5, 3.0)
NUM_KEYPOINTS = 25
NUM_BODY_JOINTS = 23
# E_pcl's error model: loose clothing up to 5 cm, the LiDAR's 1 % range error at 4 m, and a mask that
# leaks onto the background at the silhouette for up to 5 % of the points, up to 1 m behind the person
CLOTHING_MAX_M = 0.05
DEPTH_SIGMA_M = 0.04
MASK_LEAK_SHARE = 0.05
MASK_LEAK_M = 1.0
STAGE3_TRANS_M = 0.05  # stage 3 may move the root by about stage 2's root error (a few cm)


def tail_rad(error_deg: tuple[float, float]) -> float:
    """An angle error's tail [rad]: its mean + 2 SD, of (mean, SD) [deg]."""
    return float(np.radians(error_deg[0] + 2 * error_deg[1]))


def e_rec_bound(lambda_p: float = 1.0, lambda_r: float = 1.0, n_sensors: int = MAX_SENSORS) -> float:
    """The per-frame E_rec [m², unitless] that ``n_sensors`` healthy sensors exceed with probability
    below 1 - :data:`QUANTILE` (see the module)."""
    var_p = (EM_POSITION_RMS_M ** 2 + SKIN_POSITION_RMS_M ** 2) / 3  # per axis [m²]
    var_r = np.radians(np.hypot(EM_ANGLE_RMS_DEG, SKIN_ANGLE_RMS_DEG)) ** 2 / 3  # per axis [rad²]
    q = chi2.ppf(1 - (1 - QUANTILE) / 2, 3 * n_sensors)
    return float((lambda_p * var_p + lambda_r * 2 * var_r) * q)


def stage2_frame_bound(lambda_2d: float, gm_sigma: float, lambda_rec: float, lambda_prior: float,
                       lambda_pcl: float, lambda_p: float = 1.0, lambda_r: float = 1.0) -> float:
    """Stage 2's per-frame energy bound from its weights (see the module): E_2D's ceiling, E*_rec's
    bound, E_prior at stage 1's angle error tail on every body joint, E_pcl at the depth error model."""
    e_2d = lambda_2d * NUM_KEYPOINTS * gm_sigma ** 2
    e_prior = lambda_prior * NUM_BODY_JOINTS * tail_rad(STAGE1_ANGLE_ERROR_DEG) ** 2
    mean_sq = (1 - MASK_LEAK_SHARE) * (CLOTHING_MAX_M ** 2 + DEPTH_SIGMA_M ** 2) + MASK_LEAK_SHARE * MASK_LEAK_M ** 2
    return e_2d + lambda_rec * e_rec_bound(lambda_p, lambda_r) + e_prior + lambda_pcl * mean_sq


def stage3_frame_bound(lambda_reg: float, lambda_trans: float) -> float:
    """Stage 3's per-frame E_reg bound: the pose (root and body, 24 joints) moved by stage 2's angle
    error tail, the translation by :data:`STAGE3_TRANS_M`."""
    pose = lambda_reg * (NUM_BODY_JOINTS + 1) * tail_rad(STAGE2_ANGLE_ERROR_DEG) ** 2
    return pose + lambda_trans * STAGE3_TRANS_M ** 2
