"""Stage 2: world alignment (paper "Stage 2", supplementary "EMP Implementation Details").

E_S2 = λ_2D E_2D + λ_rec E*_rec + λ_prior E_prior + λ_pcl E_pcl per frame, in the world frame
(the phone's ARKit frame, y up). Choices the paper leaves open, documented here:

* E*_rec evaluates E_rec (eq. 1) on the body with stage 1's root orientation and translation and
  the current body pose θ_b, so it constrains θ_b only and the EM-local frame needs no world pose.
* The paper does not state E_2D's unit. Residuals here are in percent of the image width, so λ_2D
  means the same at any resolution; ρ is Geman-McClure with σ = 5 % (about SMPLify's 100 px on
  the paper's 1920-px images). In this unit λ_2D = 0.01 weighs a keypoint error against E*_rec
  roughly as their noise levels do (keypoints ≈ 0.6 % of the width, EM 1 cm / 2.5°); pixel units
  at 1920 px would make E_2D about 400 times stronger and stage 2 would follow the keypoint
  noise (measured in ``benchmarks/stage_fits.py``).
* E_pcl uses at most ``max_points`` masked depth points per frame, spread evenly over the person
  (chosen when loading; :data:`~emdb_core.fitting.inputs.DEPTH_POINTS` by default).

Modes:

* ``paper`` — the paper's recipe: frame by frame, Adam (lr 0.01, 100 iterations), each frame
  warm-started from the previous output, the closest triangles re-selected every iteration on the
  dense mesh. Frame 0 starts as the paper says: translation at the mean of its masked depth
  points, root upright and facing the camera (sequences start in a T-pose facing it), body pose
  from stage 1.
* ``fast`` (default) — the same objective, every frame its own problem, solved ``batch`` frames at
  a time by :func:`batched_lbfgs` (per-frame curvature history and step length); a sparse body
  forward (keypoint landmarks, sensor anchors and the triangles each frame's depth points touch,
  :func:`~emdb_core.fitting.point_mesh.sparse_layout`; joints regressed exactly), closest
  triangles re-selected ``refreshes`` times. The warm start is replaced by a per-frame
  initialisation from the data (:func:`lifted_initialisation`), so no frame waits for another.
  On the CPU, E_S2 and its gradient on the sparse layout come from the compiled kernel of
  :mod:`emdb_core.fitting.compiled.world` (``compiled``, default) and the batched L-BFGS runs in
  float64 numpy; ``compiled=False`` (and any other device) uses torch autograd
  (:class:`TorchWorldEnergy`), the reference. Both implement one interface
  (:mod:`emdb_core.fitting.evaluator`), chosen once in :attr:`Stage2Problem.energy`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import cached_property
from typing import NamedTuple

import numpy as np
import torch
from smplx.lbs import batch_rodrigues

from emdb_core.body.openpose import BODY25_VERTEX_IDS, body25_from_landmarks
from emdb_core.body.posed_subset import PosedSubset
from emdb_core.body.sequence import SmplSequence
from emdb_core.fitting.batched_lbfgs import CurvatureHistory, as_numpy, batched_lbfgs, with_autograd
from emdb_core.fitting.evaluator import BODY, ROOT, TRANS, BoundEnergy, FrameEnergy, LayoutEnergy, use_compiled
from emdb_core.fitting.inputs import SequenceInputs
from emdb_core.fitting.point_mesh import ClosestFaces, point_triangle_sq, sparse_layout
from emdb_core.fitting.terms import e_2d, e_pcl, e_prior, e_rec, project_points
from emdb_core.geometry.alignment import umeyama
from emdb_core.geometry.camera import invert_rigid, project, reroot, transform, unproject
from emdb_core.geometry.rotations import aa_to_matrix
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.sensors.virtual import apply_offsets

MODES = ("fast", "paper")


@dataclass(frozen=True)
class Stage2Config:
    """``mode`` "fast" (per-frame problems from a data-driven start, batched L-BFGS on sparse
    layouts) or "paper" (frame by frame with Adam, warm-started; see the module); ``use_rec`` and
    ``use_prior`` off give the paper's two ablations. The weights of E_S2 = λ_2D E_2D + λ_rec E*_rec
    + λ_prior E_prior + λ_pcl E_pcl and of E*_rec's position and rotation parts; the keypoints'
    confidence threshold τ, Geman-McClure's σ and E_2D's unit (``keypoint_unit_px``). Adam's ``lr``
    and ``iterations`` per frame in the paper recipe; in fast mode, ``batch`` frames per solve,
    ``refreshes`` closest-triangle selections with ``max_iter`` L-BFGS evaluations after each, and
    the lifted start's ``lift_depth_m``; ``face_candidates`` nearest vertices whose triangles are
    the candidates of each depth point; ``compiled``: E_S2 from the compiled kernel on the CPU."""

    mode: str = "fast"
    use_rec: bool = True  # False: the "no E*_rec" ablation
    use_prior: bool = True  # False: the "no E_prior" ablation
    lambda_2d: float = 0.01
    lambda_rec: float = 1.0
    lambda_prior: float = 1.0
    lambda_pcl: float = 10.0
    lambda_p: float = 1.0
    lambda_r: float = 1.0
    tau: float = 0.5
    gm_sigma: float = 5.0  # Geman-McClure scale, percent of the image width
    keypoint_unit_px: float | None = None  # None: percent of the width; else pixels of this width
    lr: float = 0.01  # paper mode
    iterations: int = 100  # paper mode
    batch: int = 128  # fast mode: frames solved together (memory grows with it)
    refreshes: int = 2  # fast mode: closest-triangle re-selections
    max_iter: int = 20  # fast mode: L-BFGS evaluations per refresh
    lift_depth_m: float = 0.04  # fast mode init: a joint lies this far behind the visible surface
    face_candidates: int = 1  # nearest vertices whose triangles are candidates
    compiled: bool = True  # fast mode on the CPU: E_S2 and its gradient from the compiled kernel

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"unknown stage 2 mode {self.mode!r}; expected one of {MODES}")


ABLATIONS = {"full": {}, "no_rec": {"use_rec": False}, "no_prior": {"use_prior": False}}


def ablation(cfg: Stage2Config, name: str) -> Stage2Config:
    """``cfg`` with the named ablation of :data:`ABLATIONS` switched on."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown stage 2 ablation {name!r}; expected one of {sorted(ABLATIONS)}")
    return replace(cfg, **ABLATIONS[name])


class SparseBody(NamedTuple):
    """One fast-mode batch's bodies for the torch energy: ``subset`` poses, per frame, the BODY_25
    landmark vertices, the sensor anchors and then the vertices of the frame's selected triangles,
    whose corners in that subset are ``tri`` (B, N, 3)."""

    subset: PosedSubset
    tri: torch.Tensor


class Stage2Problem:
    """E_S2 of one sequence given its inputs and stage 1's fit. ``energy`` evaluates it on
    fast-mode layouts, with the compiled kernel or torch as the configuration chose; the paper
    recipe and the reported terms use :meth:`energies` on the dense mesh."""

    def __init__(self, sensors: BodySensors, inputs: SequenceInputs, s1: SmplSequence, cfg: Stage2Config) -> None:
        self.sensors, self.inputs, self.s1, self.cfg = sensors, inputs, s1, cfg
        self.model = sensors.model
        dev = self.model.device
        self.t = self.model.tensor
        i = inputs
        self.keypoints, self.K, self.T_cam_world = self.t(i.keypoints), self.t(i.K), self.t(i.T_cam_world)
        self.points, self.n_points = self.t(i.points_world), torch.as_tensor(i.n_points, device=dev)
        self.p_em, self.R_em, self.valid = self.t(i.p_em), self.t(i.R_em), torch.as_tensor(i.valid, device=dev)
        self.v_offset, self.Q_offset = self.t(i.v_offset), self.t(i.Q_offset)
        self.s1_root, self.s1_body, self.s1_trans = self.t(s1.poses_root), self.t(s1.poses_body), self.t(s1.trans)
        self.faces = torch.as_tensor(self.model.faces, device=dev)
        self.closest = ClosestFaces(self.model.faces, self.model.num_vertices, cfg.face_candidates)
        self.landmarks = torch.as_tensor(BODY25_VERTEX_IDS, device=dev)
        self.anchor_ids = torch.as_tensor(sensors.set.vertex_ids, device=dev)
        self.J0 = self.model.posed_subset(inputs.betas, [0]).J_rest[0]  # rest pelvis, the root's pivot
        self.pixel_scale = (cfg.keypoint_unit_px or 100.0) / i.image_size[0]

    @cached_property
    def energy(self) -> LayoutEnergy:
        """E_S2 on fast-mode layouts: :class:`TorchWorldEnergy`, or the compiled kernel
        (:class:`~emdb_core.fitting.compiled.world.CompiledWorldEnergy`) where it runs."""
        if not use_compiled(self.cfg.compiled, self.model.device):
            return TorchWorldEnergy(self)
        from emdb_core.fitting.compiled.sensor import CompiledSensorEnergy  # numba: imported only here
        from emdb_core.fitting.compiled.world import CompiledWorldEnergy

        cfg, i, s1 = self.cfg, self.inputs, self.s1
        w_rec = cfg.lambda_rec if cfg.use_rec else 0.0
        anchors = self.model.posed_subset(i.betas, self.sensors.set.vertex_ids)
        rec = CompiledSensorEnergy(anchors, self.sensors.set, i, cfg.lambda_p, cfg.lambda_r, w_rec, 0.0)
        body = self.model.posed_subset(i.betas, np.arange(self.model.num_vertices))
        x_s1 = np.concatenate([s1.poses_root, s1.poses_body, s1.trans], axis=1)
        return CompiledWorldEnergy(rec, body, self.model.faces, i, x_s1, cfg.lambda_2d, cfg.tau, cfg.gm_sigma,
                                   self.pixel_scale, cfg.lambda_pcl, cfg.lambda_prior if cfg.use_prior else 0.0,
                                   w_rec * cfg.lambda_p, w_rec * cfg.lambda_r)

    def dense_vertices(self, x: np.ndarray | torch.Tensor) -> np.ndarray:
        """All vertices (B, V, 3) of the bodies x (B, 75)."""
        with torch.no_grad():
            x = self.t(x)
            return self.model(x[:, :3], x[:, 3:72], x[:, 72:], self.inputs.betas).vertices.cpu().numpy()

    def select_faces(self, sl: slice, vertices: np.ndarray) -> np.ndarray:
        """Closest triangle ids (len, N) of the frames' depth points to the meshes (len, V, 3)."""
        return self.closest.select(self.inputs.points_world[sl], self.inputs.n_points[sl], vertices)

    def energies(self, sl: slice, root: torch.Tensor, body: torch.Tensor, trans: torch.Tensor,
                 layout: SparseBody | None) -> dict[str, torch.Tensor]:
        """Weighted per-frame terms {"2d", "pcl", "rec_star", "prior"} for frames ``sl``: on the sparse
        bodies ``layout`` or, without them, on the dense mesh with its closest triangles selected now."""
        cfg = self.cfg
        if layout is None:
            out = self.model(root, body, trans, self.inputs.betas)
            verts, joints = out.vertices, out.joints
            landmarks, anchors = verts[:, self.landmarks], verts[:, self.anchor_ids]
            tri = self.faces[torch.as_tensor(self.select_faces(sl, verts.detach().cpu().numpy()), device=verts.device)]
        else:
            verts, joints, _ = layout.subset(root, body, trans)
            n_lm, n_a = len(self.landmarks), len(self.anchor_ids)
            landmarks, anchors, tri = verts[:, :n_lm], verts[:, n_lm:n_lm + n_a], layout.tri
        def corner(k):
            return torch.gather(verts, 1, tri[..., k, None].expand(-1, -1, 3))

        sq = point_triangle_sq(self.points[sl], corner(0), corner(1), corner(2))
        x = project_points(self.K, self.T_cam_world[sl], body25_from_landmarks(joints, landmarks))
        zero = torch.zeros(root.shape[0], dtype=root.dtype, device=root.device)
        terms = {"2d": cfg.lambda_2d * e_2d(x, self.keypoints[sl], cfg.tau, cfg.gm_sigma, self.pixel_scale),
                 "pcl": cfg.lambda_pcl * e_pcl(sq, self.n_points[sl]), "rec_star": zero, "prior": zero}
        if cfg.use_rec:
            terms["rec_star"] = cfg.lambda_rec * self.e_rec_star(anchors, root, trans, sl)
        if cfg.use_prior:
            terms["prior"] = cfg.lambda_prior * e_prior(body, self.s1_body[sl])
        return terms

    def e_rec_star(self, anchors: torch.Tensor, root: torch.Tensor, trans: torch.Tensor, sl: slice) -> torch.Tensor:
        """E*_rec (T,) of frames ``sl``: eq. 1 with only the body pose θ_b optimised. The posed
        sensor anchor vertices (B, K, 3) are moved from the current root (orientation about the rest
        pelvis, and translation) to stage 1's, in EM-local space, before the virtual sensors are
        compared with the measurements, so the term does not depend on the current root."""
        R_cur, R_s1 = batch_rodrigues(root), batch_rodrigues(self.s1_root[sl])
        M = R_s1 @ R_cur.transpose(1, 2)
        v = torch.einsum("bij,bkj->bki", M, anchors - self.J0 - trans[:, None]) + self.J0 + self.s1_trans[sl, None]
        p_a, R_a = self.sensors.set.frames(v)
        p_v, R_v = apply_offsets(p_a[:, :-1], R_a[:, :-1], self.v_offset, self.Q_offset)
        return e_rec(p_v, R_v, self.p_em[sl], self.R_em[sl], self.valid[sl], self.cfg.lambda_p, self.cfg.lambda_r)

    def initial_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """Frame 0's root orientation (3,) facing the camera upright and translation (3,): the mean
        of its masked depth points (the stage 1 pelvis offset is irrelevant at this accuracy)."""
        n = int(self.inputs.n_points[0])
        if n == 0:
            raise ValueError(f"{self.inputs.name}: no masked depth points in frame 0 to initialise stage 2")
        trans = self.inputs.points_world[0, :n].mean(axis=0)
        cam = invert_rigid(self.inputs.T_cam_world[0])[:3, 3]
        d = cam - trans
        return np.array([0.0, np.arctan2(d[0], d[2]), 0.0]), trans


class TorchWorldEnergy:
    """E_S2 of a :class:`Stage2Problem` on fast-mode layouts from its torch operations (the
    reference): the :class:`~emdb_core.fitting.evaluator.LayoutEnergy` interface on the model's tensors."""

    def __init__(self, problem: Stage2Problem) -> None:
        self.problem = problem

    def start(self, x: np.ndarray) -> torch.Tensor:
        return self.problem.t(x)

    def on_layout(self, frames: slice, face_ids: np.ndarray) -> FrameEnergy:
        p = self.problem
        fixed = np.concatenate([BODY25_VERTEX_IDS, p.sensors.set.vertex_ids])
        ids, tri = sparse_layout(p.model.faces, face_ids, fixed)
        body = SparseBody(p.model.posed_subset(p.inputs.betas, ids), torch.as_tensor(tri, device=p.model.device))

        def objective(x: torch.Tensor) -> torch.Tensor:
            return sum(p.energies(frames, x[:, ROOT], x[:, BODY], x[:, TRANS], body).values())

        return BoundEnergy(self.start, with_autograd(objective))


def lifted_initialisation(problem: Stage2Problem, min_keypoints: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame root orientation and translation (T, 3) each, from the keypoints lifted to 3D.

    Each confident keypoint takes the depth of the nearest masked depth point in the image (plus
    ``lift_depth_m``) and is back-projected into the world; the rigid transform (Umeyama, no
    scale, one outlier-rejecting pass) from stage 1's keypoints (EM-local) onto them moves the
    stage 1 body into the world. Frames with fewer than ``min_keypoints`` lifted keypoints take
    the previous frame's transform (frame 0: :meth:`Stage2Problem.initial_frame`)."""
    i, cfg = problem.inputs, problem.cfg
    with torch.no_grad():
        out = problem.model.forward_sparse(
            problem.s1_root, problem.s1_body, problem.s1_trans, i.betas, BODY25_VERTEX_IDS
        )
        kp_em = body25_from_landmarks(out.joints, out.vertices).double().cpu().numpy()  # (T, 25, 3)
    T_wc = invert_rigid(i.T_cam_world)
    p_cam = transform(i.T_cam_world, i.points_world)
    z = np.clip(p_cam[..., 2], 1e-6, None)
    uv = project(i.K, p_cam)
    valid_pt = np.arange(i.points_world.shape[1])[None] < i.n_points[:, None]
    d2 = np.square(i.keypoints[:, :, None, :2] - uv[:, None]).sum(-1)
    d2[~np.broadcast_to(valid_pt[:, None], d2.shape)] = np.inf
    near = d2.argmin(-1)
    radius = 0.02 * i.image_size[0]
    usable = (i.keypoints[..., 2] >= cfg.tau) & (np.take_along_axis(d2, near[..., None], -1)[..., 0] < radius ** 2)
    depth = np.take_along_axis(z, near, 1) + cfg.lift_depth_m
    kp_world = transform(T_wc, unproject(i.K, i.keypoints[..., 0], i.keypoints[..., 1], depth))
    w = usable.astype(float)
    _, R, t = umeyama(kp_em, kp_world, w, scale=False)
    resid = np.linalg.norm(np.einsum("tij,tnj->tni", R, kp_em) + t[:, None] - kp_world, axis=-1)
    med = np.median(np.where(usable, resid, np.nan), axis=1, keepdims=True)
    w = w * (resid <= np.maximum(2.5 * np.nan_to_num(med, nan=0.0), 0.05))
    _, R, t = umeyama(kp_em, kp_world, w, scale=False)
    root, trans = reroot(R, t, aa_to_matrix(problem.s1_root.double().cpu().numpy()),
                         problem.s1_trans.double().cpu().numpy(), problem.J0.double().cpu().numpy())
    ok = w.sum(1) >= min_keypoints
    if not ok[0]:
        root[0], trans[0] = problem.initial_frame()
    for f in np.nonzero(~ok)[0]:
        if f:
            root[f], trans[f] = root[f - 1], trans[f - 1]
    return root, trans


def _progress(log: Callable[[str], None], done: int, total: int, start: float) -> None:
    elapsed = time.perf_counter() - start
    left = elapsed * (total - done) / max(done, 1)
    log(f"stage 2: {done}/{total} frames in {elapsed:.0f} s (about {left:.0f} s left)")


def _fit_fast(problem: Stage2Problem, log: Callable[[str], None]) -> tuple[np.ndarray, ...]:
    cfg, T, start = problem.cfg, problem.inputs.n_frames, time.perf_counter()
    root0, trans0 = lifted_initialisation(problem)
    x_all = np.concatenate([root0, problem.s1_body.double().cpu().numpy(), trans0], axis=1)
    evaluations = 0
    energy = problem.energy
    for s in range(0, T, cfg.batch):
        sl = slice(s, min(T, s + cfg.batch))
        x = energy.start(x_all[sl])
        history = CurvatureHistory()
        for _ in range(cfg.refreshes):
            on_layout = energy.on_layout(sl, problem.select_faces(sl, problem.dense_vertices(x)))
            x, n, history = batched_lbfgs(on_layout.value_and_grad, x, cfg.max_iter, state=history)
            evaluations += n * (sl.stop - sl.start)
        x_all[sl] = as_numpy(x)
        _progress(log, sl.stop, T, start)
    return x_all[:, :3], x_all[:, 3:72], x_all[:, 72:], evaluations / T


def _fit_paper(problem: Stage2Problem, log: Callable[[str], None]) -> tuple[np.ndarray, ...]:
    cfg, T, start = problem.cfg, problem.inputs.n_frames, time.perf_counter()
    root0, trans0 = problem.initial_frame()
    root, body, trans = problem.t(root0[None]), problem.s1_body[:1].clone(), problem.t(trans0[None])
    out = [np.zeros((T, 3)), np.zeros((T, 69)), np.zeros((T, 3))]
    for f in range(T):
        params = [p.detach().clone().requires_grad_(True) for p in (root, body, trans)]
        opt = torch.optim.Adam(params, lr=cfg.lr)
        for _ in range(cfg.iterations):
            opt.zero_grad()
            loss = sum(e.sum() for e in problem.energies(slice(f, f + 1), *params, None).values())
            loss.backward()
            opt.step()
        root, body, trans = (p.detach() for p in params)
        for o, p in zip(out, (root, body, trans)):
            o[f] = p[0].double().cpu().numpy()
        if (f + 1) % 10 == 0 or f + 1 == T:
            _progress(log, f + 1, T, start)
    return tuple(out) + (cfg.iterations,)


def evaluate_stage2(problem: Stage2Problem, root: np.ndarray, body: np.ndarray, trans: np.ndarray,
                    batch: int = 256) -> dict[str, np.ndarray]:
    """Per-frame weighted E_S2 terms (T,) of given parameters, closest triangles on the dense mesh."""
    out: dict[str, list[np.ndarray]] = {}
    with torch.no_grad():
        for s in range(0, len(root), batch):
            sl = slice(s, min(len(root), s + batch))
            terms = problem.energies(sl, problem.t(root[sl]), problem.t(body[sl]), problem.t(trans[sl]), None)
            for k, v in terms.items():
                out.setdefault(k, []).append(v.double().cpu().numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def fit_stage2(sensors: BodySensors, inputs: SequenceInputs, s1: SmplSequence, cfg: Stage2Config = Stage2Config(),
               log: Callable[[str], None] = lambda _: None) -> SmplSequence:
    """Ω^S2 in the world frame for all frames of ``inputs`` from stage 1's ``s1``; ``log`` gets the
    progress (every batch in fast mode, every 10 frames in the paper recipe).
    ``stats["evaluations"]``: objective evaluations (with gradient) per frame."""
    if s1.n_frames != inputs.n_frames:
        raise ValueError(f"{inputs.name}: stage 1 has {s1.n_frames} frames, the inputs {inputs.n_frames}")
    start = time.perf_counter()
    problem = Stage2Problem(sensors, inputs, s1, cfg)
    solve = _fit_paper if cfg.mode == "paper" else _fit_fast
    root, body, trans, evaluations = solve(problem, log)
    seconds = time.perf_counter() - start
    energies = evaluate_stage2(problem, root, body, trans)
    stats = {"evaluations": evaluations, "seconds": seconds, "seconds_per_frame": seconds / inputs.n_frames}
    return SmplSequence(root, body, trans, inputs.betas, sensors.model.gender, "world", energies, stats)
