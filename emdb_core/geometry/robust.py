"""Robust penalties of residuals, for numpy arrays and torch tensors alike."""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

Array = TypeVar("Array", np.ndarray, torch.Tensor)


def geman_mcclure(sq: Array, sigma: float, normalised: bool = False) -> Array:
    """ρ(r) = σ² r² / (σ² + r²) of squared residuals ``sq`` = r² (σ in the residuals' unit): about
    r² for |r| ≪ σ, bounded by σ² for outliers; ``normalised``: ρ/σ² = r² / (r² + σ²), in [0, 1)."""
    if normalised:
        return sq / (sq + sigma ** 2)
    return sigma ** 2 * sq / (sigma ** 2 + sq)
