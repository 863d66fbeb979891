"""The interface stage 1 and stage 2 evaluate their energies through.

An energy of B independent frames takes parameters x (B, 75) = [root axis-angle (3) | body pose
(69) [rad] | translation (3) [m]] (:data:`ROOT`, :data:`BODY`, :data:`TRANS`) and returns each
frame's value (B,) and gradient (B, 75); frame b's value depends on x[b] only, which is what
:func:`~emdb_core.fitting.batched_lbfgs.batched_lbfgs` needs. Each energy has two
implementations of the same interface: torch operations differentiated by autograd (the
reference; any device) and a compiled numba kernel with its gradient written out
(:mod:`emdb_core.fitting.compiled`; float64 numpy on the CPU). A stage picks one with
:func:`use_compiled` where it is configured, and nothing after that branches on the choice.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

ROOT, BODY, TRANS = slice(0, 3), slice(3, 72), slice(72, 75)
N_PARAMS = 75

Array = Any  # a float64 numpy array (compiled) or a tensor of the body model (torch); one solver run keeps to one


class FrameEnergy(Protocol):
    """Values and gradients of B independent frames."""

    def start(self, x: np.ndarray) -> Array:
        """Parameters (B, 75) as :meth:`value_and_grad` takes them."""

    def value_and_grad(self, x: Array) -> tuple[Array, Array]:
        """Each frame's value (B,) and gradient (B, 75) at x (B, 75)."""


class DifferentiableEnergy(FrameEnergy, Protocol):
    """A :class:`FrameEnergy` that is also a torch function, for torch's own optimisers."""

    def objective(self, x: torch.Tensor) -> torch.Tensor:
        """Each frame's value (B,) at x (B, 75), differentiable through autograd."""


def use_compiled(compiled: bool, device: torch.device) -> bool:
    """Whether a stage configured with ``compiled`` evaluates its energy with the compiled kernel:
    asked for, and the body model on the CPU (the kernels run there only)."""
    return compiled and device.type == "cpu"


class LayoutEnergy(Protocol):
    """Stage 2's energy on fast-mode layouts: a :class:`FrameEnergy` per batch of frames and its
    depth points' selected triangles."""

    def start(self, x: np.ndarray) -> Array:
        """Parameters (B, 75) as the bound energies take them."""

    def on_layout(self, frames: slice, face_ids: np.ndarray) -> FrameEnergy:
        """The energy of the sequence's ``frames`` with the triangles ``face_ids`` (B, N) of the
        body model's faces as their depth points' closest."""


@dataclass(frozen=True)
class BoundEnergy:
    """A :class:`FrameEnergy` made of its two functions."""

    start: Callable[[np.ndarray], Array]
    value_and_grad: Callable[[Array], tuple[Array, Array]]
