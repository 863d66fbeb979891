"""Temporal refinement of stage 2: each frame weighed by its own certainty, the motion by its jerk.

Stage 2 fits every frame on its own, so what the data leave loose in a frame (a depth along the
camera ray, a twist the keypoints do not see) the solver settles differently from one frame to the
next, and the fit shakes. This step keeps what each frame's data determine and lets the motion
decide the rest. Around stage 2's solution x̂_t (75 parameters: root, body pose [rad], translation
[m], world frame) it minimises, over the corrections δ_t,

    Σ_t ½ δ_tᵀ H_t δ_t  +  λ/2 Σ_t ‖Δ³ (p_t + G_t δ_t)‖²

where H_t is E_S2's Hessian at x̂_t (central differences of its gradient on the frame's sparse
layout, negative eigenvalues dropped: a direction the data do not hold has no stiffness), p_t the
world positions of the 24 joints and the BODY25 landmark vertices, G_t their Jacobian, and Δ³ the
third difference over frames (minimum jerk). The problem is quadratic, so one sparse solve per
window gives the correction; windows overlap and are cross-faded.

**λ from the error model.** E_S2 weighs its terms as their noise levels do, in E*_rec's unit: a
sensor position residual r [m] costs λ_rec λ_p ‖r‖², its negative log-likelihood is
‖r‖² / (2 σ_p²), so E_S2 ≈ 2 σ_p² / (λ_rec λ_p) × NLL (σ_p² per axis from the EM and skin errors of
:mod:`error_model`). A Gaussian prior on each point's third difference with per-axis SD σ_j has
NLL ‖Δ³p‖² / (2 σ_j²); in E_S2's unit λ = 2 σ_p² / (λ_rec λ_p σ_j²). σ_j is human motion's own jerk
as EMDB's released motion has it: the paper's EMP jitter 3.5 ± 1.0 [10 m/s³] (Table 1) at its
tail, mean + 2 SD, so fast motion is not held to the mean. That jitter is a mean norm over 24
joints of which 9 (pelvis, ankles, feet, wrists, hands) are set to zero, so the joints it counts
move 24/15 times as much; a mean norm of a 3-D Gaussian is σ_j · 2√(2/π).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.linalg import spsolve

from emdb_core.body.openpose import BODY25_VERTEX_IDS
from emdb_core.body.sequence import SmplSequence
from emdb_core.fitting.batched_lbfgs import as_numpy
from emdb_core.fitting.error_model import EM_POSITION_RMS_M, SKIN_POSITION_RMS_M
from emdb_core.fitting.evaluator import N_PARAMS, FrameEnergy
from emdb_core.fitting.inputs import SequenceInputs
from emdb_core.fitting.stage2 import Stage2Config, Stage2Problem, evaluate_stage2
from emdb_core.fitting.stage3.chunks import chunk_ranges, merge_chunks
from emdb_core.io.emdb_pickle import EMDB_FPS
from emdb_core.sensors.body_sensors import BodySensors

EMP_JITTER = (3.5, 1.0)  # the paper's Table 1, EMP's jitter [10 m/s³], mean and SD
JITTER_JOINTS, JITTER_COUNTED = 24, 15  # the jitter's mean runs over 24 joints, 9 of them zeroed (docs/metrics.md)


@dataclass(frozen=True)
class TemporalConfig:
    """``motion_jitter``: the jerk prior's scale, a jitter [10 m/s³] (default: EMP's tail, see the
    module); ``step``: the finite-difference step of the Hessian [rad, m]; ``window`` and
    ``overlap``: frames solved together and shared by neighbours; ``batch``: frames whose Hessians
    are computed together; ``fps``: the frame rate of the fit."""

    motion_jitter: float = EMP_JITTER[0] + 2 * EMP_JITTER[1]
    step: float = 1e-3
    window: int = 240
    overlap: int = 30
    batch: int = 128
    fps: float = EMDB_FPS

    def __post_init__(self) -> None:
        if self.motion_jitter <= 0 or self.step <= 0 or self.fps <= 0:
            raise ValueError("motion_jitter, step and fps must be positive")
        if not 0 <= self.overlap < self.window or self.window < 8:
            raise ValueError(f"need 0 <= overlap < window and window >= 8, got {self.overlap}, {self.window}")


def jerk_weight(cfg: TemporalConfig, s2: Stage2Config) -> float:
    """λ of the jerk prior in E_S2's unit [1/m²] (see the module)."""
    var_p = (EM_POSITION_RMS_M ** 2 + SKIN_POSITION_RMS_M ** 2) / 3  # per axis [m²]
    mean_norm = 10.0 * cfg.motion_jitter / cfg.fps ** 3 * JITTER_JOINTS / JITTER_COUNTED  # mean ‖Δ³p‖ [m]
    var_j = (mean_norm / (2 * np.sqrt(2 / np.pi))) ** 2  # per axis [m²]
    return 2 * var_p / (s2.lambda_rec * s2.lambda_p * var_j)


def frame_hessians(problem: Stage2Problem, x: np.ndarray, step: float, batch: int,
                   log: Callable[[str], None] = lambda _: None) -> np.ndarray:
    """E_S2's Hessians (T, 75, 75) at the parameters ``x`` (T, 75), positive semi-definite: central
    differences of the gradient of ``problem.energy`` (the compiled kernel on the CPU) on each
    frame's layout (closest triangles selected at ``x``), symmetrised, negative eigenvalues set to
    zero."""
    T, start = len(x), time.perf_counter()
    H = np.empty((T, N_PARAMS, N_PARAMS))
    for s in range(0, T, batch):
        sl = slice(s, min(T, s + batch))
        energy = problem.energy.on_layout(sl, problem.select_faces(sl, problem.dense_vertices(x[sl])))
        for k in range(N_PARAMS):
            up, down = x[sl].copy(), x[sl].copy()
            up[:, k] += step
            down[:, k] -= step
            H[sl, :, k] = (_gradient(energy, up) - _gradient(energy, down)) / (2 * step)
        log(f"temporal refinement: Hessians of {sl.stop}/{T} frames in {time.perf_counter() - start:.0f} s")
    H = 0.5 * (H + H.transpose(0, 2, 1))
    w, V = np.linalg.eigh(H)
    return np.einsum("tij,tj,tkj->tik", V, np.clip(w, 0.0, None), V)


def _gradient(energy: FrameEnergy, x: np.ndarray) -> np.ndarray:
    return as_numpy(energy.value_and_grad(energy.start(x))[1])


def point_jacobians(problem: Stage2Problem, x: np.ndarray, batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """The prior's points, world positions (T, P, 3) [m] of the 24 joints and the BODY25 landmark
    vertices, and their Jacobians (T, 3P, 75) with respect to the parameters ``x`` (T, 75)."""
    subset = problem.model.posed_subset(problem.inputs.betas, BODY25_VERTEX_IDS)
    points, jac = [], []
    for s in range(0, len(x), batch):
        xs = torch.as_tensor(x[s:s + batch], dtype=torch.float64)

        def positions(xb: torch.Tensor) -> torch.Tensor:
            xb = problem.t(xb)
            v, j, _ = subset(xb[:, :3], xb[:, 3:72], xb[:, 72:])
            return torch.cat([j, v], dim=1).double()

        with torch.no_grad():
            points.append(positions(xs).numpy())
        # frames are independent, so the Jacobian of the batch sum holds every frame's own rows
        J = torch.autograd.functional.jacobian(lambda xb: positions(xb).sum(0).reshape(-1), xs, vectorize=True)
        jac.append(J.permute(1, 0, 2).numpy())
    return np.concatenate(points), np.concatenate(jac)


def third_difference(n: int) -> sp.csr_matrix:
    """Δ³ over ``n`` frames, (n - 3, n)."""
    return sp.diags([-1.0, 3.0, -3.0, 1.0], [0, 1, 2, 3], shape=(n - 3, n), format="csr")


def solve_window(H: np.ndarray, points: np.ndarray, G: np.ndarray, lam: float) -> np.ndarray:
    """The corrections δ (W, 75) minimising Σ ½ δᵀHδ + λ/2 ‖Δ³(p + Gδ)‖² over one window of
    Hessians H (W, 75, 75), points (W, P, 3) and Jacobians G (W, 3P, 75). A ridge of 1e-9 of the
    mean stiffness keeps directions that neither the data nor the points see at stage 2's value."""
    W, n_p = len(H), G.shape[1]
    D = sp.kron(third_difference(W), sp.identity(n_p), format="csr")  # (3P(W-3), 3PW)
    DG = D @ sp.block_diag(list(G), format="csr")  # (3P(W-3), 75W)
    ridge = 1e-9 * max(float(np.trace(H, axis1=1, axis2=2).mean()) / N_PARAMS, 1e-12)
    A = sp.block_diag(list(H), format="csr") + lam * (DG.T @ DG) + ridge * sp.identity(W * N_PARAMS)
    b = -lam * (DG.T @ (D @ points.reshape(-1)))
    return spsolve(A.tocsc(), b).reshape(W, N_PARAMS)


def refine_in_time(sensors: BodySensors, inputs: SequenceInputs, s1: SmplSequence, s2: SmplSequence,
                   cfg: TemporalConfig = TemporalConfig(), s2_cfg: Stage2Config | None = None,
                   log: Callable[[str], None] = lambda _: None) -> SmplSequence:
    """Stage 2's fit ``s2`` refined over time (see the module), world frame; ``s2_cfg`` gives E_S2's
    weights (default: stage 2's; its mode does not matter, the Hessians come from the fast layout).
    The energies are E_S2's terms at the refined parameters; ``stats`` hold the weight λ, the mean
    correction of the translation [mm] and the seconds."""
    if not s1.n_frames == s2.n_frames == inputs.n_frames:
        raise ValueError(f"{inputs.name}: stage 1 has {s1.n_frames} frames, stage 2 {s2.n_frames}, "
                         f"the inputs {inputs.n_frames}")
    if s2.n_frames < 8:
        raise ValueError(f"{inputs.name}: {s2.n_frames} frames are too few to refine over time")
    start = time.perf_counter()
    s2_cfg = s2_cfg or Stage2Config()
    problem = Stage2Problem(sensors, inputs, s1, replace(s2_cfg, mode="fast", compiled=True))
    x = np.concatenate([s2.poses_root, s2.poses_body, s2.trans], axis=1)
    H = frame_hessians(problem, x, cfg.step, cfg.batch, log)
    points, G = point_jacobians(problem, x)
    lam = jerk_weight(cfg, s2_cfg)
    parts = []
    for a, b in chunk_ranges(len(x), cfg.window, cfg.overlap):
        xw = x[a:b] + solve_window(H[a:b], points[a:b], G[a:b], lam)
        parts.append((a, replace(s2, poses_root=xw[:, :3], poses_body=xw[:, 3:72], trans=xw[:, 72:], energies={},
                                 stats={})))
    fit = merge_chunks(parts, len(x))
    seconds = time.perf_counter() - start
    log(f"temporal refinement: {len(x)} frames in {seconds:.0f} s, λ = {lam:.3g}")
    energies = evaluate_stage2(problem, fit.poses_root, fit.poses_body, fit.trans)
    moved_mm = 1000 * float(np.linalg.norm(fit.trans - s2.trans, axis=1).mean())
    stats = {"jerk_weight": lam, "trans_correction_mm": moved_mm, "seconds": seconds,
             "seconds_per_frame": seconds / len(x)}
    return replace(fit, energies=energies, stats=stats)
