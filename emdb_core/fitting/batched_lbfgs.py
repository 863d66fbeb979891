"""L-BFGS over a batch of independent problems at once (one per frame).

``fun(x)`` maps parameters (B, n) to per-problem objectives (B,) and their gradients (B, n);
problem b's value may depend on ``x[b]`` only (a :class:`~emdb_core.fitting.evaluator.FrameEnergy`'s
``value_and_grad``). Torch objectives get both from one backward pass of the sum
(:func:`with_autograd`); the compiled kernels return them as float64 numpy arrays, and the solver
then runs in numpy, whose operations cost far less overhead at these sizes. Each problem keeps
its own curvature history, scaling and step length (backtracking Armijo line search), so easy
frames do not wait for hard ones and one step size is never shared across frames.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from emdb_core.fitting.evaluator import Array


def as_numpy(x: Array) -> np.ndarray:
    """Parameters as the solver returns them (numpy, or a tensor on any device) as a float64 array."""
    return x if isinstance(x, np.ndarray) else x.detach().double().cpu().numpy()


def with_autograd(objective: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[torch.Tensor], tuple]:
    """``objective`` (B, n) -> (B,) as ``fun`` for :func:`batched_lbfgs`: values and gradients."""
    def value_and_grad(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = x.detach().requires_grad_(True)
        f = objective(x)
        (g,) = torch.autograd.grad(f.sum(), x)
        return f.detach(), g

    return value_and_grad


@dataclass
class CurvatureHistory:
    """Per-row solver state: the last curvature pairs s, y (B, n), 1/(s·y) (B,) (0 for a rejected
    pair) and the step length each row tries next (B,)."""

    S: list[Array] = field(default_factory=list)
    Y: list[Array] = field(default_factory=list)
    rho: list[Array] = field(default_factory=list)
    step: Array | None = None


def batched_lbfgs(fun: Callable[[Array], tuple[Array, Array]], x0: Array, iterations: int, history: int = 10,
                  c1: float = 1e-4, rtol: float = 1e-6, first_move: float = 0.05,
                  state: CurvatureHistory | None = None) -> tuple[Array, int, CurvatureHistory]:
    """Minimise each row's objective with ``iterations`` batched evaluations of ``fun`` (each gives
    every row's value and gradient); returns the parameters (B, n), the evaluations and the solver
    state, which a caller may pass back in when the objective changed only slightly.

    Each iteration tries one step per row: a row whose trial fails the Armijo test (with ``rtol``
    of its value as float32 rounding slack) stays put and halves its step for the next iteration,
    so backtracking never re-evaluates rows that already succeeded. Without curvature history a
    row's first step moves no parameter by more than ``first_move``."""
    xp = np if isinstance(x0, np.ndarray) else torch
    x = x0.copy() if xp is np else x0.detach().clone()
    f, g = fun(x)
    evaluations = 1
    state = state or CurvatureHistory()
    S, Y, rho = state.S, state.Y, state.rho
    step = xp.ones_like(f) if state.step is None else state.step
    def dot(a, b):
        return (a * b).sum(-1)

    for _ in range(iterations - 1):
        fresh = first_move / xp.clip(xp.amax(abs(g), -1), 1e-12, None)
        q = g * 1.0
        alpha = []
        for s, y, r in zip(reversed(S), reversed(Y), reversed(rho)):  # the two-loop recursion
            a = r * dot(s, q)
            q -= a[:, None] * y
            alpha.append(a)
        if S:
            gamma = xp.where(rho[-1] > 0, dot(S[-1], Y[-1]) / xp.clip(dot(Y[-1], Y[-1]), 1e-20, None), fresh)
        else:
            gamma = fresh
        d = gamma[:, None] * q
        for s, y, r, a in zip(S, Y, rho, reversed(alpha)):
            d += s * (a - r * dot(y, d))[:, None]
        d = -d
        gd = dot(g, d)
        bad = ~(gd < 0)
        if bad.any():  # not a descent direction: steepest descent for those rows, forget their history
            d[bad] = -fresh[bad, None] * g[bad]
            gd = dot(g, d)
            rho[:] = [xp.where(bad, 0.0, r) for r in rho]
        trial = x + step[:, None] * d
        f_t, g_t = fun(trial)
        evaluations += 1
        ok = xp.isfinite(f_t) & (f_t <= f + c1 * step * gd + rtol * abs(f))
        s, y = xp.where(ok[:, None], trial - x, 0.0), xp.where(ok[:, None], g_t - g, 0.0)
        sy = dot(s, y)
        S.append(s)
        Y.append(y)
        rho.append(xp.where(ok & (sy > 1e-10), 1.0 / xp.clip(sy, 1e-10, None), 0.0))
        if len(S) > history:
            S.pop(0), Y.pop(0), rho.pop(0)
        x, f, g = xp.where(ok[:, None], trial, x), xp.where(ok, f_t, f), xp.where(ok[:, None], g_t, g)
        step = xp.where(ok, 1.0, 0.5 * step)
    state.step = step
    return x, evaluations, state
