"""Registration of the SMPL shape β to the subject's A-pose scan (supplementary, "SMPL Registration
to Multi-View Data"), in two stages:

1. 3D keypoint term E_J: BODY_25 keypoints triangulated (weighted DLT) from the studio views
   against the model's, fitting root, pose, translation and β, with small pose/shape priors.
2. + the two-sided robust surface term E_S: scan points to the model surface and model vertices to
   the scan surface (point-to-plane distances at the nearest vertex, Geman-McClure robustifier).
   The scan is taken as the body plus a thin layer of tight clothing, ``clothing_m`` thick. In the
   paper's recipe (:data:`PAPER_REGISTRATION`) signed distances make the model lie within the
   scan: model vertices outside the scan and scan points inside the model get ``inside_weight``
   times the weight; by default both sides weigh the same, as the layer is modelled.

β is then fixed for the subject. Positions in metres, in the studio frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree

from emdb_core.body.model import BodyModel
from emdb_core.body.openpose import BODY25_NAMES, body25_from_body
from emdb_core.body.skeleton import JOINT
from emdb_core.calibration.joint_centres import BoneLengths
from emdb_core.geometry.robust import geman_mcclure
from emdb_core.geometry.triangulation import projection_matrix, triangulate
from emdb_core.io.artefacts import require
from emdb_core.io.studio import StudioCamera

A_POSE_SHOULDER_RAD = 0.8
# The registration's error model (``docs/checks.md``): what 10 betas leave of a person's surface
# (about 1 cm RMS, smooth over about 12 cm), the tight clothing's 2-6 mm against the 4 mm assumed,
# and the multi-view scan's noise; the detector's systematic keypoint offsets from SMPL's joints
# (3-5 cm) and the triangulation's error (2 px at 3 m).
SURFACE_RMS_M = 0.012
SURFACE_LENGTH_M = 0.12
BODY_AREA_M2 = 2.0
CLOTHING_SPREAD_M = 0.002
SCAN_NOISE_M = 0.002
KEYPOINT_OFFSET_M = 0.05
TRIANGULATION_SIGMA_M = 0.006


def scan_fit_bounds() -> tuple[float, float]:
    """The bounds [m] of a healthy registration's model-to-scan mean |distance| and keypoint RMS:
    the mean |d| of a normal surface error (σ from the error model above) plus 3.09 standard errors
    of a mean over the body's independent patches, the 99.9th percentile (a smooth field with
    correlation length L has one independent value per 2πL², the integral of its covariance); the
    keypoints' systematic offset plus 3 σ of triangulation."""
    sigma = float(np.sqrt(SURFACE_RMS_M ** 2 + CLOTHING_SPREAD_M ** 2 / 3 + SCAN_NOISE_M ** 2))
    patches = BODY_AREA_M2 / (2 * np.pi * SURFACE_LENGTH_M ** 2)
    mean_abs = sigma * np.sqrt(2 / np.pi)
    spread = sigma * np.sqrt(1 - 2 / np.pi) / np.sqrt(patches)
    return float(mean_abs + 3.09 * spread), KEYPOINT_OFFSET_M + 3 * TRIANGULATION_SIGMA_M


def scan_fit_check(shape: SubjectShape) -> tuple[bool, dict[str, float | str]]:
    """Whether ``shape`` fits its scan within :func:`scan_fit_bounds`, and the figures (with the reason)."""
    surface, keypoints = scan_fit_bounds()
    ok = bool(shape.model_to_scan_m <= surface and shape.keypoint_rms_m <= keypoints)
    return ok, {"model_to_scan_mm": 1000 * shape.model_to_scan_m, "model_to_scan_bound_mm": 1000 * surface,
                "keypoint_rms_mm": 1000 * shape.keypoint_rms_m, "keypoint_rms_bound_mm": 1000 * keypoints,
                "reason": f"the registered body lies {1000 * shape.model_to_scan_m:.1f} mm (mean) from the scan "
                          f"(bound {1000 * surface:.1f} mm: the body model's, clothing's and scan's errors at the "
                          f"99.9th percentile) and its keypoints {1000 * shape.keypoint_rms_m:.0f} mm RMS from the "
                          f"triangulated ones (bound {1000 * keypoints:.0f} mm)"}


@dataclass
class SubjectShape:
    """The registered shape, the subject-level artefact: ``betas`` (10,) fixed for the subject, the
    body model's ``gender``, the registered A-pose (``poses_root`` (3,), ``poses_body`` (69,),
    ``trans`` (3,) [m], studio frame); residuals: keypoint RMS [m], scan-to-model and model-to-scan
    mean |distance| [m]; the keypoints used, and the loss per iteration (not stored)."""

    betas: np.ndarray
    gender: str
    poses_root: np.ndarray
    poses_body: np.ndarray
    trans: np.ndarray
    keypoint_rms_m: float
    scan_to_model_m: float
    model_to_scan_m: float
    keypoints_used: int
    losses: list[float] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """Flat arrays for an ``.npz`` artefact (:meth:`from_arrays` reads them back)."""
        return {"betas": self.betas, "gender": np.asarray(self.gender), "poses_root": self.poses_root,
                "poses_body": self.poses_body, "trans": self.trans,
                "residuals_m": np.array([self.keypoint_rms_m, self.scan_to_model_m, self.model_to_scan_m]),
                "keypoints_used": np.asarray(self.keypoints_used)}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> SubjectShape:
        require(a, ("betas", "gender", "poses_root", "poses_body", "trans", "residuals_m", "keypoints_used"))
        if a["betas"].shape != (10,) or not np.all(np.isfinite(a["betas"])):
            raise ValueError(f"betas must be 10 finite numbers, got shape {a['betas'].shape}")
        kp, s2m, m2s = (float(x) for x in a["residuals_m"])
        return cls(a["betas"].astype(np.float64), str(a["gender"]), a["poses_root"], a["poses_body"], a["trans"], kp,
                   s2m, m2s, int(a["keypoints_used"]))


def triangulate_keypoints(
    cameras: list[StudioCamera], keypoints: list[np.ndarray], min_conf: float = 0.3
) -> np.ndarray:
    """BODY_25 points (25, 3) from one detection (25, 3) per camera (NaN where < 2 views)."""
    P = np.stack([projection_matrix(c.K, c.T_cam_world) for c in cameras])
    uv = np.stack([k[:, :2] for k in keypoints])
    w = np.stack([np.where(k[:, 2] >= min_conf, k[:, 2], 0.0) for k in keypoints])
    return triangulate(P, uv, w)[0]


SURFACE_SIGMA_M = 0.01  # the Geman-McClure scale of E_S's point-to-plane distances


def e_j(kp: torch.Tensor, kp_target: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """E_J: the w-weighted mean of ‖x̂_j − x_j‖² [m²] of the model's BODY_25 keypoints (25, 3)
    against the triangulated ones (25, 3); ``w`` (25,) is 0 where a keypoint was not triangulated."""
    return ((kp - kp_target) ** 2).sum(-1).mul(w).sum() / w.sum()


def e_s(d_scan_to_model: torch.Tensor, d_model_to_scan: torch.Tensor, inside_weight: float,
        sigma_m: float = SURFACE_SIGMA_M) -> torch.Tensor:
    """E_S, two-sided: the mean Geman-McClure ρ(d)/σ² (in [0, 1)) of the signed point-to-plane
    distances [m] of scan points to the model (> 0 outside it) and of model vertices to the scan
    (> 0 outside it). Scan points inside the model and model vertices outside the scan weigh
    ``inside_weight`` times more, so the model moves inside the scan."""
    w_s2m = torch.where(d_scan_to_model < 0, inside_weight, 1.0)
    w_m2s = torch.where(d_model_to_scan > 0, inside_weight, 1.0)

    return ((w_s2m * geman_mcclure(d_scan_to_model ** 2, sigma_m, normalised=True)).mean()
            + (w_m2s * geman_mcclure(d_model_to_scan ** 2, sigma_m, normalised=True)).mean())


def _signed_plane_distance(points: np.ndarray, surface: np.ndarray, normals: np.ndarray,
                           tree: cKDTree) -> tuple[np.ndarray, np.ndarray]:
    _, idx = tree.query(points)
    return idx, np.einsum("ij,ij->i", points - surface[idx], normals[idx])


@dataclass(frozen=True)
class RegistrationConfig:
    """The registration's optimisation (Adam in both phases). ``iters``, ``keypoint_weights`` and
    ``learning_rates`` are per phase (keypoints, then surface).

    - E_J [m²] weighs 100 in the keypoint phase, so a 5 cm keypoint error (0.25) outweighs the
      priors; 10 in the surface phase, where E_S (a mean ρ/σ² in [0, 1)) decides and the keypoints,
      which carry the detector's 3-5 cm systematic offsets (:data:`KEYPOINT_OFFSET_M`), only keep
      the limbs from sliding along the surface.
    - The surface phase's 400 steps at 0.01 bring a subject 1-2 SD from the mean shape within the
      scan-fit bound, where 250 at 0.005 left 14.5 mm; the keypoint phase takes larger steps (0.02)
      from the mean shape.
    - The priors are weak on purpose: ``beta_prior`` per SD² of β (1 SD costs what a 3 mm keypoint
      error does in the keypoint phase) and ``pose_prior`` per rad² from the A-pose, so only what the
      data does not see (β's smallest directions, a bone's twist) stays at its start.
    - ``bone_weight`` per unit of χ² of the functional bone lengths (:mod:`joint_centres`), in both
      phases, where ``register_shape`` is given them (the pipeline gives none: the paper's recipe,
      scan and keypoints only): a bone 1 σ (7-12 mm) off costs what a 14 mm keypoint error does in
      the keypoint phase. ``benchmarks/shape_registration.py`` compares the two.
    - ``refresh`` steps between nearest-vertex correspondence updates (two k-d tree queries).
    - The scan is the body plus ``clothing_m`` of tight clothing; model vertices outside the scan and
      scan points inside the model weigh ``inside_weight`` times more; ``n_scan_points`` of the
      scan's vertices are matched. The paper weighs them more (5 in :data:`PAPER_REGISTRATION`) so
      that the model lies within clothing it does not model; here the layer is subtracted, and the
      extra weight only turns the scan's symmetric errors into a shrunken body: on the bench without
      noise, started from the true β, 1.2-2.0 mm mean T-pose joint error with 5 against 0.3-0.8 mm
      with 1 (``docs/experiments.md``)."""

    iters: tuple[int, int] = (150, 400)
    keypoint_weights: tuple[float, float] = (100.0, 10.0)
    learning_rates: tuple[float, float] = (0.02, 0.01)
    beta_prior: float = 1e-3
    pose_prior: float = 1e-2
    bone_weight: float = 2e-2
    refresh: int = 10
    clothing_m: float = 0.004
    inside_weight: float = 1.0
    n_scan_points: int = 20000


PAPER_REGISTRATION = RegistrationConfig(inside_weight=5.0)  # the paper's recipe: points outside weigh more


def initial_a_pose(kp3d: np.ndarray, scan_vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The registration's start: root (3,) upright, facing where the hips of the triangulated
    BODY_25 ``kp3d`` (25, 3) say, body pose (69,) the A-pose (arms :data:`A_POSE_SHOULDER_RAD`
    down), translation (3,) [m] at the mid-hip (the scan's centroid where it was not triangulated)."""
    side = kp3d[BODY25_NAMES.index("LHip")] - kp3d[BODY25_NAMES.index("RHip")]
    root = np.array([0.0, float(np.arctan2(-side[2], side[0])), 0.0])
    body = np.zeros(69)
    for joint, sign in (("left_shoulder", -1.0), ("right_shoulder", 1.0)):  # about the z axis, the arms down
        body[3 * (JOINT[joint] - 1) + 2] = sign * A_POSE_SHOULDER_RAD
    mid_hip = kp3d[BODY25_NAMES.index("MidHip")]
    return root, body, mid_hip if np.isfinite(mid_hip).all() else np.nanmean(scan_vertices, axis=0)


def vertex_normals(v: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Unit area-weighted vertex normals (V, 3) of the mesh ``v`` (V, 3), ``faces`` (F, 3)."""
    # index_select (here and for the matches), whose reverse adds in a fixed order: the reverse of
    # v[faces[:, k]] adds in parallel, so float32 rounding, and with it the registered β, varied
    # from run to run
    a, b, c = (v.index_select(0, faces[:, k]) for k in range(3))
    fn = torch.linalg.cross(b - a, c - a, dim=1)
    n = torch.zeros_like(v).index_add_(0, faces[:, 0], fn).index_add_(0, faces[:, 1], fn).index_add_(0, faces[:, 2], fn)
    return torch.nn.functional.normalize(n, dim=1)


class _Registration:
    """The parameters being fitted (β, root, body pose, translation; float32) and their terms."""

    def __init__(self, model: BodyModel, kp3d: np.ndarray, scan_vertices: np.ndarray, cfg: RegistrationConfig,
                 bones: BoneLengths | None) -> None:
        dt = torch.float32
        root, body, trans = initial_a_pose(kp3d, scan_vertices)
        self.model, self.cfg = model, cfg
        self.params = {
            "betas": torch.zeros(10, dtype=dt, requires_grad=True),
            "root": torch.as_tensor(root, dtype=dt).clone().requires_grad_(True),
            "body": torch.as_tensor(body, dtype=dt).clone().requires_grad_(True),
            "trans": torch.as_tensor(trans, dtype=dt).clone().requires_grad_(True),
        }
        self.body_init = self.params["body"].detach().clone()
        self.kp_ok = np.isfinite(kp3d[:, 0])
        self.kp_t = torch.as_tensor(np.nan_to_num(kp3d), dtype=dt)
        self.kp_w = torch.as_tensor(self.kp_ok, dtype=dt)
        self.losses: list[float] = []
        self.bones = bones if bones is not None and cfg.bone_weight > 0 else None
        if self.bones is not None:
            self.bone_ids = torch.as_tensor(self.bones.joints)
            self.bone_t = torch.as_tensor(self.bones.length_m, dtype=dt)
            self.bone_w = torch.as_tensor(cfg.bone_weight / self.bones.sigma_m ** 2, dtype=dt)

    def rest_joints(self) -> torch.Tensor:
        """The shaped rest joints (24, 3) [m] of the current β."""
        smpl = self.model.smpl
        v = smpl.v_template + torch.einsum("vcl,l->vc", smpl.shapedirs, self.params["betas"].to(smpl.shapedirs.dtype))
        return (self.model.J_regressor @ v).to(torch.float32)

    def e_bones(self) -> torch.Tensor:
        """The functional bone lengths' weighted χ² (0 in the paper's recipe)."""
        if self.bones is None:
            return torch.zeros(())
        J = self.rest_joints()
        length = (J.index_select(0, self.bone_ids[:, 0]) - J.index_select(0, self.bone_ids[:, 1])).norm(dim=1)
        return (self.bone_w * (length - self.bone_t) ** 2).sum()

    def posed(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The model's vertices (V, 3) and BODY_25 keypoints (25, 3) [m]."""
        p = self.params
        out = self.model(p["root"][None], p["body"][None], p["trans"][None], p["betas"])
        return out.vertices[0], body25_from_body(out.joints, out.vertices)[0]

    def priors(self) -> torch.Tensor:
        p, cfg = self.params, self.cfg
        return (cfg.beta_prior * (p["betas"] ** 2).sum() + cfg.pose_prior * ((p["body"] - self.body_init) ** 2).sum()
                + self.e_bones())

    def e_j(self, kp: torch.Tensor) -> torch.Tensor:
        return e_j(kp, self.kp_t, self.kp_w)

    def adam(self, phase: int, loss: Callable[[int], torch.Tensor],
             after: Callable[[int], None] = lambda _: None) -> None:
        """Phase ``phase``'s Adam steps on ``loss(step)``; ``after(steps done)`` follows each step."""
        opt = torch.optim.Adam(self.params.values(), lr=self.cfg.learning_rates[phase])
        for step in range(self.cfg.iters[phase]):
            opt.zero_grad()
            value = loss(step)
            value.backward()
            opt.step()
            self.losses.append(float(value.detach()))
            after(step + 1)


def register_shape(model: BodyModel, scan_vertices: np.ndarray, scan_normals: np.ndarray, kp3d: np.ndarray,
                   cfg: RegistrationConfig = RegistrationConfig(), seed: int = 0,
                   log: Callable[[str], None] = lambda _: None, bones: BoneLengths | None = None,
                   betas_init: np.ndarray | None = None) -> SubjectShape:
    """Fit β (and the A-pose) to a scan (V, 3) with normals and triangulated BODY_25 ``kp3d`` (25, 3)
    [m], studio frame, and the functional ``bones`` where given: the keypoint phase (E_J, the bones
    and the priors), then the surface phase (E_S, E_J, the bones and the priors), as ``cfg`` sets
    them, from ``betas_init`` (the mean shape if None); ``log`` gets a line after the keypoint phase
    and every 50 steps of the surface phase."""
    fit = _Registration(model, kp3d, scan_vertices, cfg, bones)
    if betas_init is not None:
        with torch.no_grad():
            fit.params["betas"].copy_(torch.as_tensor(betas_init[:10], dtype=torch.float32))
    rng = np.random.default_rng(seed)
    scan_p = scan_vertices[rng.choice(len(scan_vertices), min(cfg.n_scan_points, len(scan_vertices)), replace=False)]
    scan_tree = cKDTree(scan_vertices)
    faces = model.faces_t
    fit.adam(0, lambda _: fit.e_j(fit.posed()[1]) * cfg.keypoint_weights[0] + fit.priors())
    log(f"shape registration: keypoint phase done ({cfg.iters[0]} steps, loss {fit.losses[-1]:.4g})")
    sp, scan_v_t, scan_n_t = (torch.tensor(a, dtype=torch.float32) for a in (scan_p, scan_vertices, scan_normals))
    match: dict[str, torch.Tensor] = {}

    def surface_loss(step: int) -> torch.Tensor:
        if step % cfg.refresh == 0:  # correspondences: the nearest vertices either way
            with torch.no_grad():
                v_np = fit.posed()[0].double().numpy()
            match["s2m"] = torch.as_tensor(cKDTree(v_np).query(scan_p)[1])
            match["m2s"] = torch.as_tensor(scan_tree.query(v_np)[1])
        v, kp = fit.posed()
        n = vertex_normals(v, faces)
        s2m, m2s = match["s2m"], match["m2s"]
        d_s2m = ((sp - v.index_select(0, s2m)) * n.index_select(0, s2m)).sum(-1) - cfg.clothing_m  # > 0: outside
        d_m2s = ((v - scan_v_t[m2s]) * scan_n_t[m2s]).sum(-1) + cfg.clothing_m  # > 0: model vertex outside the scan
        return e_s(d_s2m, d_m2s, cfg.inside_weight) + fit.e_j(kp) * cfg.keypoint_weights[1] + fit.priors()

    def progress(done: int) -> None:
        if done % 50 == 0 or done == cfg.iters[1]:
            log(f"shape registration: surface step {done}/{cfg.iters[1]}, loss {fit.losses[-1]:.4g}")

    fit.adam(1, surface_loss, progress)
    return _registered(fit, scan_p, scan_vertices, scan_normals, scan_tree, kp3d)


def _registered(fit: _Registration, scan_p: np.ndarray, scan_vertices: np.ndarray, scan_normals: np.ndarray,
                scan_tree: cKDTree, kp3d: np.ndarray) -> SubjectShape:
    """The fitted shape with its residuals: keypoint RMS, and both sides' mean |plane distance|."""
    with torch.no_grad():
        v, kp = fit.posed()
        v_np = v.double().numpy()
        ok = fit.kp_ok
        kp_err = np.linalg.norm(kp.double().numpy()[ok] - kp3d[ok], axis=1)
        _, d1 = _signed_plane_distance(scan_p, v_np, vertex_normals(v, fit.model.faces_t).double().numpy(),
                                       cKDTree(v_np))
        _, d2 = _signed_plane_distance(v_np, scan_vertices, scan_normals, scan_tree)
    p = {k: t.detach().double().numpy() for k, t in fit.params.items()}
    return SubjectShape(p["betas"], fit.model.gender, p["root"], p["body"], p["trans"],
                        float(np.sqrt(np.mean(kp_err ** 2))), float(np.mean(np.abs(d1))), float(np.mean(np.abs(d2))),
                        int(ok.sum()), fit.losses)
