"""Stage 1: SMPL fitted to the EM measurements in EM-local space (paper "Stage 1", supplementary
"EMP Implementation Details").

E_S1 = λ_rec E_rec + λ_bp E_bp, batched over all T frames. The root is initialised per frame by
the rigid alignment (Umeyama, no scale) of the T-pose virtual sensors to the measured positions;
pass 1 optimises root orientation and translation only, pass 2 all parameters. β is fixed.

Modes: ``paper`` runs both passes as the paper does, one L-BFGS over the whole sequence (lr 1.0,
strong Wolfe line search, ``max_iter`` 20 per step, 5 steps). ``fast`` (default) minimises the
same objective frame by frame with the batched L-BFGS (:mod:`batched_lbfgs`), every frame with its
own curvature history and step length (``fast_root_iterations`` and ``fast_iterations``
evaluations for the two passes).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from emdb_core.fitting.batched_lbfgs import batched_lbfgs
from emdb_core.fitting.inputs import SequenceInputs
from emdb_core.fitting.result import BodyFit
from emdb_core.fitting.terms import e_bp, e_rec
from emdb_core.geometry.alignment import umeyama
from emdb_core.geometry.rotations import matrix_to_aa
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.sensors.virtual import apply_offsets


MODES = ("fast", "paper")


@dataclass(frozen=True)
class Stage1Config:
    mode: str = "fast"
    fast_root_iterations: int = 10
    fast_iterations: int = 400  # 120 stopped short: objective 10x above, jitter 8.9 vs 1.8 on clean data
    lr: float = 1.0
    max_iter: int = 20
    steps: int = 5
    lambda_p: float = 1.0
    lambda_r: float = 1.0
    lambda_rec: float = 1.0
    lambda_bp: float = 1e-5

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"unknown stage 1 mode {self.mode!r}; expected one of {MODES}")


def virtual_sensors(sensors: BodySensors, poses_root: torch.Tensor, poses_body: torch.Tensor, trans: torch.Tensor,
                    inputs: SequenceInputs) -> tuple[torch.Tensor, torch.Tensor]:
    """Virtual sensor poses (T, S, 3)/(T, S, 3, 3) of the body with the calibrated offsets."""
    p_a, R_a = sensors.anchor_frames(poses_root, poses_body, trans, inputs.betas)
    as_t = lambda x: torch.as_tensor(x, dtype=p_a.dtype, device=p_a.device)  # noqa: E731
    return apply_offsets(p_a[:, :-1], R_a[:, :-1], as_t(inputs.v_offset), as_t(inputs.Q_offset))


def rest_alignment(sensors: BodySensors, inputs: SequenceInputs) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame root orientation (T, 3) and translation (T, 3) placing the T-pose body so its
    virtual sensors best match the measured positions (EM-local)."""
    zeros = torch.zeros(1, 3)
    with torch.no_grad():
        p_rest, _ = virtual_sensors(sensors, zeros, torch.zeros(1, 69), zeros, inputs)
        J0 = sensors.model.forward_sparse(zeros, torch.zeros(1, 69), zeros, inputs.betas, [0]).joints[0, 0]
    p_rest, J0 = p_rest[0].double().numpy(), J0.double().numpy()
    _, R, t = umeyama(np.broadcast_to(p_rest, inputs.p_em.shape), inputs.p_em, inputs.valid.astype(float), scale=False)
    return matrix_to_aa(R), t + np.einsum("tij,j->ti", R, J0) - J0


def stage1_energies(sensors: BodySensors, inputs: SequenceInputs, cfg: Stage1Config, poses_root: torch.Tensor,
                    poses_body: torch.Tensor, trans: torch.Tensor) -> dict[str, torch.Tensor]:
    """Weighted per-frame terms {"rec", "bp"} (T,)."""
    p_v, R_v = virtual_sensors(sensors, poses_root, poses_body, trans, inputs)
    as_t = lambda x: torch.as_tensor(x, dtype=p_v.dtype)  # noqa: E731
    rec = e_rec(p_v, R_v, as_t(inputs.p_em), as_t(inputs.R_em), torch.as_tensor(inputs.valid), cfg.lambda_p, cfg.lambda_r)
    return {"rec": cfg.lambda_rec * rec, "bp": cfg.lambda_bp * e_bp(poses_body)}


def lbfgs(params: list[torch.Tensor], loss_fn, lr: float, max_iter: int, steps: int) -> int:
    """Minimise ``loss_fn()`` over ``params`` with L-BFGS (strong Wolfe); returns evaluations."""
    opt = torch.optim.LBFGS(params, lr=lr, max_iter=max_iter, line_search_fn="strong_wolfe")
    calls = 0

    def closure() -> torch.Tensor:
        nonlocal calls
        calls += 1
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        return loss

    for _ in range(steps):
        opt.step(closure)
    return calls


def fit_stage1(sensors: BodySensors, inputs: SequenceInputs, cfg: Stage1Config = Stage1Config(),
               log: Callable[[str], None] = lambda _: None) -> BodyFit:
    """Ω^S1 in EM-local space for all frames of ``inputs`` (all frames at once); ``log`` gets a line
    after each phase (root only, then all parameters)."""
    start = time.perf_counter()
    root0, trans0 = rest_alignment(sensors, inputs)
    dt = sensors.model.smpl.v_template.dtype
    T = inputs.n_frames
    x = torch.as_tensor(np.concatenate([root0, np.zeros((T, 69)), trans0], axis=1), dtype=dt)
    energies = lambda x: stage1_energies(sensors, inputs, cfg, x[:, :3], x[:, 3:72], x[:, 72:])  # noqa: E731
    per_frame = lambda x: sum(energies(x).values())  # noqa: E731
    if cfg.mode == "paper":
        root, trans = x[:, :3].clone().requires_grad_(True), x[:, 72:].clone().requires_grad_(True)
        body = x[:, 3:72].clone().requires_grad_(True)
        total = lambda: per_frame(torch.cat([root, body, trans], 1)).sum()  # noqa: E731
        calls = lbfgs([root, trans], total, cfg.lr, cfg.max_iter, cfg.steps)
        log(f"stage 1: root phase done in {time.perf_counter() - start:.0f} s ({calls} evaluations)")
        calls += lbfgs([root, trans, body], total, cfg.lr, cfg.max_iter, cfg.steps)
        x = torch.cat([root, body, trans], 1).detach()
    else:
        body0 = x[:, 3:72]
        xr, calls, _ = batched_lbfgs(lambda r: per_frame(torch.cat([r[:, :3], body0, r[:, 3:]], 1)),
                                     x[:, [0, 1, 2, 72, 73, 74]], cfg.fast_root_iterations)
        log(f"stage 1: root phase done in {time.perf_counter() - start:.0f} s ({calls} evaluations)")
        x = torch.cat([xr[:, :3], body0, xr[:, 3:]], 1)
        x, n, _ = batched_lbfgs(per_frame, x, cfg.fast_iterations)
        calls += n
    with torch.no_grad():
        result = {k: v.double().numpy() for k, v in energies(x).items()}
    seconds = time.perf_counter() - start
    log(f"stage 1: {T} frames done in {seconds:.0f} s ({calls} evaluations)")
    x = x.double().numpy()
    return BodyFit(x[:, :3], x[:, 3:72], x[:, 72:], inputs.betas, "em", result,
                   {"evaluations": calls, "seconds": seconds, "seconds_per_frame": seconds / T})
