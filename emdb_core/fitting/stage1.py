"""Stage 1: SMPL fitted to the EM measurements in EM-local space (paper "Stage 1", supplementary
"EMP Implementation Details").

E_S1 = λ_rec E_rec + λ_bp E_bp, batched over all T frames. The root is initialised per frame by
the rigid alignment (Umeyama, no scale) of the T-pose virtual sensors to the measured positions;
pass 1 optimises root orientation and translation only, pass 2 all parameters. β is fixed.

Modes: ``paper`` runs both passes as the paper does, one L-BFGS over the whole sequence (lr 1.0,
strong Wolfe line search, ``max_iter`` 20 per step, 5 steps). ``fast`` (default) minimises the
same objective frame by frame with the batched L-BFGS (:mod:`batched_lbfgs`), every frame with its
own curvature history and step length, from a better start: the keyframes (every
``keyframe_step``-th frame and the last) are fitted first from the T-pose (both passes,
``fast_root_iterations`` and ``keyframe_iterations`` evaluations), then every frame starts from the
body pose slerped (per joint) between its two keyframes, its root aligned (Umeyama) to that
body's virtual sensors, and all parameters get ``fast_iterations`` evaluations. Frames stay independent
problems; only their starting points share information, as the paper's frame-to-frame warm start
does, without its serial order.

Fast motion (a jog's shank turns ~90° between two keyframes) and the paper recipe's T-pose start
can leave a frame in a wrong basin (a limb folded the other way) while its neighbours are right.
:func:`neighbour_restarts` (``restart_sweeps``; on by default in ``fast``, off in the paper recipe)
starts each frame whose E_S1 is an outlier against the frames around it again from its neighbours'
solutions and keeps a restart where E_S1 drops, sweep after sweep over the outliers next to the
frames that changed, so a right solution spreads into a run of wrong ones. The objective decides,
so a restart never makes a frame's E_S1 worse.

On the CPU both modes evaluate E_S1 and its gradient with the compiled kernel of
:mod:`emdb_core.fitting.compiled.sensor` (``compiled``, default), and ``fast``'s batched L-BFGS then
runs in float64 numpy; ``compiled=False`` (and any other device) uses torch autograd
(:class:`TorchSensorEnergy`), the reference. Both implement one interface
(:mod:`emdb_core.fitting.evaluator`), chosen once in :class:`Stage1Problem`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from scipy.ndimage import median_filter
from scipy.spatial.transform import Rotation, Slerp
from scipy.stats import chi2

from emdb_core.body.sequence import SmplSequence
from emdb_core.fitting.batched_lbfgs import as_numpy, batched_lbfgs, with_autograd
from emdb_core.fitting.error_model import QUANTILE
from emdb_core.fitting.evaluator import BODY, N_PARAMS, ROOT, TRANS, DifferentiableEnergy, use_compiled
from emdb_core.fitting.inputs import SequenceInputs
from emdb_core.fitting.terms import e_bp, e_rec
from emdb_core.geometry.alignment import umeyama
from emdb_core.geometry.rotations import matrix_to_aa
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.sensors.virtual import apply_offsets

MODES = ("fast", "paper")
RESTART_WINDOW = 15  # frames either side whose E_S1 a frame is judged against (1 s at 30 fps)


@dataclass(frozen=True)
class Stage1Config:
    """``mode`` "fast" (keyframes from the T-pose, then every frame from their slerp, batched) or
    "paper" (all frames at once from the T-pose, root then all parameters); the iteration counts
    are objective evaluations; L-BFGS ``lr``, ``max_iter`` evaluations per step and ``steps`` in the
    paper recipe; the weights of E_S1 = λ_rec E_rec + λ_bp E_bp and of E_rec's position and
    rotation parts."""

    mode: str = "fast"
    compiled: bool = True  # E_S1 and its gradient from the compiled kernel (CPU), else torch autograd
    fast_root_iterations: int = 10
    keyframe_step: int = 8
    keyframe_iterations: int = 400  # from the T-pose
    fast_iterations: int = 60  # from the keyframes' interpolation
    restart_sweeps: int | None = None  # neighbour restarts (None: 30 in fast mode, 0 in the paper recipe)
    # the paper recipe's L-BFGS
    lr: float = 1.0
    max_iter: int = 20
    steps: int = 5
    # weights
    lambda_p: float = 1.0
    lambda_r: float = 1.0
    lambda_rec: float = 1.0
    lambda_bp: float = 1e-5

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"unknown stage 1 mode {self.mode!r}; expected one of {MODES}")

    @property
    def sweeps(self) -> int:
        """Neighbour-restart sweeps at most: ``restart_sweeps``, by default 30 in fast mode and 0 in the
        paper recipe."""
        return self.restart_sweeps if self.restart_sweeps is not None else (30 if self.mode == "fast" else 0)


class Stage1Problem:
    """E_S1 of the frames of ``inputs``; parameters x (B, 75) = [root (3) | body (69) | trans (3)].
    ``energy`` evaluates it, with the compiled kernel or torch as the configuration chose."""

    def __init__(self, sensors: BodySensors, inputs: SequenceInputs, cfg: Stage1Config) -> None:
        self.sensors, self.inputs, self.cfg = sensors, inputs, cfg
        self.t = sensors.model.tensor
        self.p_em, self.R_em = self.t(inputs.p_em), self.t(inputs.R_em)
        self.valid = torch.as_tensor(inputs.valid, device=sensors.model.device)
        self.v_offset, self.Q_offset = self.t(inputs.v_offset), self.t(inputs.Q_offset)
        self.anchors = sensors.model.posed_subset(inputs.betas, sensors.set.vertex_ids)
        self.energy: DifferentiableEnergy = TorchSensorEnergy(self)
        if use_compiled(cfg.compiled, sensors.model.device):
            from emdb_core.fitting.compiled.sensor import CompiledSensorEnergy  # numba: imported only here

            self.energy = CompiledSensorEnergy(self.anchors, sensors.set, inputs, cfg.lambda_p, cfg.lambda_r,
                                               cfg.lambda_rec, cfg.lambda_bp)

    def virtual_sensors(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Virtual sensor poses (B, S, 3)/(B, S, 3, 3) of the bodies ``x`` with the calibrated offsets."""
        p_a, R_a = self.sensors.set.frames(self.anchors(x[:, ROOT], x[:, BODY], x[:, TRANS])[0])
        return apply_offsets(p_a[:, :-1], R_a[:, :-1], self.v_offset, self.Q_offset)

    def energies(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Weighted per-frame terms {"rec", "bp"} (B,) of all frames, from torch operations."""
        cfg = self.cfg
        p_v, R_v = self.virtual_sensors(x)
        rec = e_rec(p_v, R_v, self.p_em, self.R_em, self.valid, cfg.lambda_p, cfg.lambda_r)
        return {"rec": cfg.lambda_rec * rec, "bp": cfg.lambda_bp * e_bp(x[:, BODY])}

    def aligned(self, poses_body: np.ndarray) -> np.ndarray:
        """Parameters (B, 75): each frame's body pose (B, 69) with the root orientation and
        translation that best match its virtual sensors to the measured positions (Umeyama, no
        scale, the root turning about the pelvis)."""
        B = len(poses_body)
        with torch.no_grad():
            x = self.t(np.concatenate([np.zeros((B, 3)), poses_body, np.zeros((B, 3))], axis=1))
            p_body = self.virtual_sensors(x)[0].double().cpu().numpy()
        _, R, t = umeyama(p_body, self.inputs.p_em, self.inputs.valid.astype(float), scale=False)
        J0 = self.anchors.J_rest[0].double().cpu().numpy()
        trans = t + np.einsum("tij,j->ti", R, J0) - J0
        return np.concatenate([matrix_to_aa(R), poses_body, trans], axis=1)


class TorchSensorEnergy:
    """E_S1 of a :class:`Stage1Problem` from its torch operations (the reference): the
    :class:`~emdb_core.fitting.evaluator.DifferentiableEnergy` interface on the model's tensors."""

    def __init__(self, problem: Stage1Problem) -> None:
        self.problem = problem

    def start(self, x: np.ndarray) -> torch.Tensor:
        return self.problem.t(x)

    def objective(self, x: torch.Tensor) -> torch.Tensor:
        return sum(self.problem.energies(x).values())

    def value_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return with_autograd(self.objective)(x)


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


def _fit_batched(problem: Stage1Problem, poses_body: np.ndarray, iterations: int,
                 root_iterations: int = 0) -> tuple[np.ndarray, int]:
    """Batched L-BFGS from ``poses_body`` (B, 69) with aligned roots; with ``root_iterations``, a
    root-only pass first. Returns the parameters (B, 75) and the evaluations."""
    energy = problem.energy
    x = energy.start(problem.aligned(poses_body))
    calls = 0
    if root_iterations:
        root = [*range(N_PARAMS)[ROOT], *range(N_PARAMS)[TRANS]]

        def root_only(r):
            x[:, root] = r
            f, g = energy.value_and_grad(x)
            return f, g[:, root]

        x[:, root], calls, _ = batched_lbfgs(root_only, x[:, root], root_iterations)
    x, n, _ = batched_lbfgs(energy.value_and_grad, x, iterations)
    return as_numpy(x), calls + n


def slerp_joints(keys: np.ndarray, poses_keys: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Axis-angle poses (F, 3J) at ``frames``, each joint's rotation slerped between the poses
    (K, 3J) [rad] at the increasing ``keys`` (K,) (held at the ends)."""
    if len(keys) == 1:
        return np.repeat(poses_keys, len(frames), axis=0)
    at = np.clip(frames, keys[0], keys[-1])
    return np.concatenate([Slerp(keys, Rotation.from_rotvec(poses_keys[:, j:j + 3]))(at).as_rotvec()
                           for j in range(0, poses_keys.shape[1], 3)], axis=1)


def keyframes(n_frames: int, step: int) -> np.ndarray:
    """Every ``step``-th frame and the last (K,)."""
    return np.unique(np.r_[np.arange(0, n_frames, step), n_frames - 1])


def suspicious_frames(f: np.ndarray, n_sensors: int) -> np.ndarray:
    """Indices of the frames whose E_S1 ``f`` (T,) is an outlier against the frames within
    :data:`RESTART_WINDOW` of them: above their median by the ratio that a healthy frame's E_rec, a
    scaled χ² with 3·``n_sensors`` degrees of freedom, exceeds with probability 1 - :data:`~emdb_core.
    fitting.error_model.QUANTILE` (about 1.9 for 12 sensors)."""
    dof = 3 * max(n_sensors, 1)
    ratio = chi2.ppf(QUANTILE, dof) / chi2.median(dof)
    return np.flatnonzero(f > ratio * median_filter(f, size=2 * RESTART_WINDOW + 1, mode="nearest"))


def neighbour_restarts(problem: Stage1Problem, x: np.ndarray,
                       log: Callable[[str], None] = lambda _: None) -> tuple[np.ndarray, float]:
    """Ω^S1 (T, 75) of ``problem``'s frames after restarting the :func:`suspicious_frames` of x
    (T, 75) from their neighbours' body poses (``fast_iterations`` evaluations each), keeping a
    restart where it lowers E_S1 by more than 1 %; each later sweep (``sweeps`` at most) retries the
    suspicious neighbours of the frames the last one changed. Returns the parameters and the
    evaluations per frame."""
    sensors, inputs, cfg = problem.sensors, problem.inputs, problem.cfg
    T = len(x)
    f = objective_per_frame(problem, x)
    n_sensors = int(inputs.valid.sum(1).max()) if T else 0
    todo, evaluations, fixed, sweeps = suspicious_frames(f, n_sensors), 0.0, set(), 0
    while len(todo) and sweeps < cfg.sweeps:
        sweeps += 1
        sub = Stage1Problem(sensors, inputs.take(todo), cfg)
        best_x, best_f = x[todo].copy(), f[todo].copy()
        for step in (-1, 1):
            src = np.clip(todo + step, 0, T - 1)
            x_new, n = _fit_batched(sub, x[src, 3:72], cfg.fast_iterations)
            f_new = objective_per_frame(sub, x_new)
            better = (src != todo) & (f_new < best_f * 0.99)
            best_x[better], best_f[better] = x_new[better], f_new[better]
            evaluations += n * len(todo) / T
        improved = best_f < f[todo]
        changed = todo[improved]
        x[changed], f[changed] = best_x[improved], best_f[improved]
        fixed.update(changed.tolist())
        near = np.unique(np.clip(np.r_[changed - 1, changed + 1], 0, T - 1))
        todo = np.intersect1d(near, suspicious_frames(f, n_sensors))
    log(f"stage 1: neighbour restarts changed {len(fixed)} frames in {sweeps} sweeps; "
        f"{len(suspicious_frames(f, n_sensors))} remain outliers")
    return x, evaluations


def objective_per_frame(problem: Stage1Problem, x: np.ndarray) -> np.ndarray:
    """E_S1 per frame (T,) of ``problem`` at parameters x (T, 75), as float64 numpy."""
    with torch.no_grad():
        return as_numpy(problem.energy.objective(problem.t(x)))


def fit_stage1(sensors: BodySensors, inputs: SequenceInputs, cfg: Stage1Config = Stage1Config(),
               log: Callable[[str], None] = lambda _: None) -> SmplSequence:
    """Ω^S1 in EM-local space for all frames of ``inputs``; ``log`` gets a line after each phase.
    ``stats["evaluations"]``: objective evaluations (with gradient) per frame."""
    start = time.perf_counter()
    T = inputs.n_frames
    problem = Stage1Problem(sensors, inputs, cfg)
    if cfg.mode == "paper":
        x = problem.t(problem.aligned(np.zeros((T, 69))))
        root, trans = x[:, :3].clone().requires_grad_(True), x[:, 72:].clone().requires_grad_(True)
        body = x[:, 3:72].clone().requires_grad_(True)

        def total() -> torch.Tensor:
            return problem.energy.objective(torch.cat([root, body, trans], 1)).sum()

        evaluations = lbfgs([root, trans], total, cfg.lr, cfg.max_iter, cfg.steps)
        log(f"stage 1: root phase done in {time.perf_counter() - start:.0f} s ({evaluations} evaluations)")
        evaluations += lbfgs([root, trans, body], total, cfg.lr, cfg.max_iter, cfg.steps)
        x = as_numpy(torch.cat([root, body, trans], 1))
    else:
        keys = keyframes(T, cfg.keyframe_step)
        x_keys, n_keys = _fit_batched(Stage1Problem(sensors, inputs.take(keys), cfg), np.zeros((len(keys), 69)),
                                      cfg.keyframe_iterations, cfg.fast_root_iterations)
        log(f"stage 1: {len(keys)} keyframes done in {time.perf_counter() - start:.0f} s ({n_keys} evaluations)")
        body0 = slerp_joints(keys, x_keys[:, 3:72], np.arange(T))
        x, n = _fit_batched(problem, body0, cfg.fast_iterations)
        evaluations = n + n_keys * len(keys) / T
    if cfg.sweeps:
        x, n = neighbour_restarts(problem, x, log)
        evaluations += n
    with torch.no_grad():
        result = {k: v.double().cpu().numpy() for k, v in problem.energies(problem.t(x)).items()}
    seconds = time.perf_counter() - start
    log(f"stage 1: {T} frames done in {seconds:.0f} s ({evaluations:.0f} evaluations per frame)")
    return SmplSequence(x[:, :3], x[:, 3:72], x[:, 72:], inputs.betas, sensors.model.gender, "em", result,
                        {"evaluations": evaluations, "seconds": seconds, "seconds_per_frame": seconds / T})
