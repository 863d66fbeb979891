"""The terms of E_S3 (paper eq. 5; V2A's losses), in torch. Colours in [0, 1], SDF values and
translations [m], poses axis-angle [rad]; each returns a scalar over the rays or samples of a step,
except :func:`e_reg`, which returns one value per frame.

    E_S3 = λ_rgb E_rgb + λ_eik E_eik + E_dec + E_reg
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def e_rgb(rgb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """E_rgb: mean L1 |C(r) − Ĉ(r)| of rendered colours (R, 3) against the pixels' (R, 3)."""
    return (rgb - target).abs().mean()


def e_eik(sdf_gradients: torch.Tensor) -> torch.Tensor:
    """E_eik: mean (‖∇d(x)‖ − 1)² of the human SDF's gradients (N, 3) at sampled points."""
    return ((sdf_gradients.norm(dim=-1) - 1) ** 2).mean()


def e_dec(opacity: torch.Tensor, mask: torch.Tensor, lambda_mask: float, lambda_bce: float) -> torch.Tensor:
    """E_dec, the scene decomposition: λ_mask BCE(O(r), mask(r)) of the human's opacity (R,)
    against the person mask (R,) in {0, 1}, plus λ_bce times the mean binary entropy H(O(r)) (V2A's
    term that drives every ray to all human or all background). ``opacity`` is clamped to
    [1e-4, 1 − 1e-4] by the caller."""
    entropy = -(opacity * opacity.log() + (1 - opacity) * (1 - opacity).log()).mean()
    return lambda_mask * F.binary_cross_entropy(opacity, mask) + lambda_bce * entropy


def e_reg(omega: torch.Tensor, omega_s2: torch.Tensor, lambda_reg: float, lambda_trans: float) -> torch.Tensor:
    """E_reg per frame (B,): λ_reg ‖θ − θ^S2‖² on the pose θ = [θ_r, θ_b] plus λ_trans ‖t − t^S2‖² on
    the translation, of Ω = [θ_r (3) | θ_b (69) | t (3)] (B, 75) against stage 2's (B, 75)."""
    change = (omega - omega_s2) ** 2
    return lambda_reg * change[:, :72].sum(1) + lambda_trans * change[:, 72:].sum(1)
