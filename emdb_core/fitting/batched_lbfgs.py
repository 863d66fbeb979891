"""L-BFGS over a batch of independent problems at once (one per frame).

``fun(x)`` maps parameters (B, n) to per-problem objectives (B,); problem b's value may depend on
``x[b]`` only, so one backward pass of the sum gives every problem's gradient. Each problem keeps
its own curvature history, scaling and step length (backtracking Armijo line search), so easy
frames do not wait for hard ones and one step size is never shared across frames.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch


def _value_and_grad(fun: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x = x.detach().requires_grad_(True)
    f = fun(x)
    (g,) = torch.autograd.grad(f.sum(), x)
    return f.detach(), g


@dataclass
class CurvatureHistory:
    """Per-row solver state: the last curvature pairs s, y (B, n), 1/(s·y) (B,) (0 for a rejected
    pair) and the step length each row tries next (B,)."""

    S: list[torch.Tensor] = field(default_factory=list)
    Y: list[torch.Tensor] = field(default_factory=list)
    rho: list[torch.Tensor] = field(default_factory=list)
    step: torch.Tensor | None = None


def batched_lbfgs(fun: Callable[[torch.Tensor], torch.Tensor], x0: torch.Tensor, iterations: int, history: int = 10,
                  c1: float = 1e-4, rtol: float = 1e-6, first_move: float = 0.05,
                  state: CurvatureHistory | None = None) -> tuple[torch.Tensor, int, CurvatureHistory]:
    """Minimise each row's objective with ``iterations`` batched evaluations (each a forward and a
    backward pass over all B rows); returns the parameters (B, n), the evaluations and the solver
    state, which a caller may pass back in when the objective changed only slightly.

    Each iteration tries one step per row: a row whose trial fails the Armijo test (with ``rtol``
    of its value as float32 rounding slack) stays put and halves its step for the next iteration,
    so backtracking never re-evaluates rows that already succeeded. Without curvature history a
    row's first step moves no parameter by more than ``first_move``."""
    x = x0.detach().clone()
    f, g = _value_and_grad(fun, x)
    evaluations = 1
    state = state or CurvatureHistory()
    S, Y, rho = state.S, state.Y, state.rho
    step = torch.ones_like(f) if state.step is None else state.step
    def dot(a, b):
        return (a * b).sum(-1)

    for _ in range(iterations - 1):
        fresh = first_move / g.abs().amax(-1).clamp_min(1e-12)
        q = g.clone()
        alpha = []
        for s, y, r in zip(reversed(S), reversed(Y), reversed(rho)):
            a = r * dot(s, q)
            q -= a[:, None] * y
            alpha.append(a)
        if S:
            gamma = torch.where(rho[-1] > 0, dot(S[-1], Y[-1]) / dot(Y[-1], Y[-1]).clamp_min(1e-20), fresh)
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
            rho[:] = [torch.where(bad, 0.0, r) for r in rho]
        trial = x + step[:, None] * d
        f_t, g_t = _value_and_grad(fun, trial)
        evaluations += 1
        ok = torch.isfinite(f_t) & (f_t <= f + c1 * step * gd + rtol * f.abs())
        s, y = torch.where(ok[:, None], trial - x, 0.0), torch.where(ok[:, None], g_t - g, 0.0)
        sy = dot(s, y)
        S.append(s)
        Y.append(y)
        rho.append(torch.where(ok & (sy > 1e-10), 1.0 / sy.clamp_min(1e-10), 0.0))
        if len(S) > history:
            S.pop(0), Y.pop(0), rho.pop(0)
        x, f, g = torch.where(ok[:, None], trial, x), torch.where(ok, f_t, f), torch.where(ok[:, None], g_t, g)
        step = torch.where(ok, 1.0, 0.5 * step)
    state.step = step
    return x, evaluations, state
