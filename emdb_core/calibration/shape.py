"""Registration of the SMPL shape β to the subject's A-pose scan (supplementary, "SMPL Registration
to Multi-View Data"), in two stages:

1. 3D keypoint term E_J: BODY_25 keypoints triangulated (weighted DLT) from the studio views
   against the model's, fitting root, pose, translation and β, with small pose/shape priors.
2. + the two-sided robust surface term E_S: scan points to the model surface and model vertices to
   the scan surface (point-to-plane distances at the nearest vertex, Geman-McClure robustifier).
   Signed distances make the model lie within the scan: model vertices outside the scan and scan
   points inside the model get ``inside_weight`` times the weight. The scan is taken as the body
   plus a thin layer of tight clothing, ``clothing_m`` thick.

β is then fixed for the subject. Positions in metres, in the studio frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree

from emdb_core.body.model import BodyModel
from emdb_core.body.openpose import body25_from_body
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


def register_shape(
    model: BodyModel,
    scan_vertices: np.ndarray,
    scan_normals: np.ndarray,
    kp3d: np.ndarray,
    clothing_m: float = 0.004,
    inside_weight: float = 5.0,
    iters: tuple[int, int] = (150, 400),
    keypoint_weights: tuple[float, float] = (100.0, 10.0),
    learning_rates: tuple[float, float] = (0.02, 0.01),
    n_scan_points: int = 20000,
    seed: int = 0,
    log: Callable[[str], None] = lambda _: None,
) -> SubjectShape:
    """Fit β (and the A-pose) to a scan (V, 3) with normals and triangulated BODY_25 ``kp3d`` (25, 3):
    Adam, ``iters`` steps of the keypoint phase and of the surface phase, E_J weighted by
    ``keypoint_weights`` and ``learning_rates`` in each. The surface phase's 400 steps at 0.01 bring
    a subject 1-2 SD from the mean shape to within the scan-fit bound, where 250 at 0.005 left
    14.5 mm; ``log`` gets a line after the keypoint phase and every 50 steps of the surface phase."""
    dt = torch.float32
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(scan_vertices), min(n_scan_points, len(scan_vertices)), replace=False)
    scan_p = scan_vertices[pick]
    scan_tree = cKDTree(scan_vertices)
    kp_ok = np.isfinite(kp3d[:, 0])
    kp_t = torch.as_tensor(np.nan_to_num(kp3d), dtype=dt)
    kp_w = torch.as_tensor(kp_ok, dtype=dt)
    # initial guess: the A-pose, facing the direction given by the hips, pelvis at the mid-hip
    left, right = kp3d[12], kp3d[9]
    side = left - right
    yaw = float(np.arctan2(-side[2], side[0]))
    body0 = np.zeros(69)
    body0[3 * 15 + 2], body0[3 * 16 + 2] = -A_POSE_SHOULDER_RAD, A_POSE_SHOULDER_RAD
    mid_hip = kp3d[8] if kp_ok[8] else np.nanmean(scan_vertices, axis=0)
    params = {
        "betas": torch.zeros(10, dtype=dt, requires_grad=True),
        "root": torch.tensor([0.0, yaw, 0.0], dtype=dt, requires_grad=True),
        "body": torch.as_tensor(body0, dtype=dt).clone().requires_grad_(True),
        "trans": torch.as_tensor(mid_hip, dtype=dt).clone().requires_grad_(True),
    }
    body_init = params["body"].detach().clone()
    faces = model.faces_t
    losses: list[float] = []

    def posed():
        out = model(params["root"][None], params["body"][None], params["trans"][None], params["betas"])
        return out.vertices[0], body25_from_body(out.joints, out.vertices)[0]

    def vertex_normals(v: torch.Tensor) -> torch.Tensor:
        fn = torch.linalg.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]], dim=1)
        n = (
            torch.zeros_like(v)
            .index_add_(0, faces[:, 0], fn)
            .index_add_(0, faces[:, 1], fn)
            .index_add_(0, faces[:, 2], fn)
        )
        return torch.nn.functional.normalize(n, dim=1)

    def priors() -> torch.Tensor:
        return 1e-3 * (params["betas"] ** 2).sum() + 1e-2 * ((params["body"] - body_init) ** 2).sum()

    opt = torch.optim.Adam(params.values(), lr=learning_rates[0])
    for _ in range(iters[0]):
        opt.zero_grad()
        _, kp = posed()
        loss = e_j(kp, kp_t, kp_w) * keypoint_weights[0] + priors()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    log(f"shape registration: keypoint phase done ({iters[0]} steps, loss {losses[-1]:.4g})")
    opt = torch.optim.Adam(params.values(), lr=learning_rates[1])
    sp = torch.as_tensor(scan_p, dtype=dt)
    scan_v_t = torch.tensor(scan_vertices, dtype=dt)
    scan_n_t = torch.tensor(scan_normals, dtype=dt)
    for it in range(iters[1]):
        if it % 10 == 0:  # correspondences: nearest vertices, refreshed every 10 steps
            with torch.no_grad():
                v_np = posed()[0].double().numpy()
            s2m_idx = torch.as_tensor(cKDTree(v_np).query(scan_p)[1])
            m2s_idx = torch.as_tensor(scan_tree.query(v_np)[1])
        opt.zero_grad()
        v, kp = posed()
        n = vertex_normals(v)
        d_s2m = ((sp - v[s2m_idx]) * n[s2m_idx]).sum(-1) - clothing_m  # > 0: scan point outside model
        d_m2s = ((v - scan_v_t[m2s_idx]) * scan_n_t[m2s_idx]).sum(-1) + clothing_m  # > 0: model vertex outside scan
        loss = e_s(d_s2m, d_m2s, inside_weight) + e_j(kp, kp_t, kp_w) * keypoint_weights[1] + priors()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if (it + 1) % 50 == 0 or it + 1 == iters[1]:
            log(f"shape registration: surface step {it + 1}/{iters[1]}, loss {losses[-1]:.4g}")
    with torch.no_grad():
        v, kp = posed()
        v_np = v.double().numpy()
        kp_err = np.linalg.norm(kp.double().numpy()[kp_ok] - kp3d[kp_ok], axis=1)
        _, d1 = _signed_plane_distance(scan_p, v_np, vertex_normals(v).double().numpy(), cKDTree(v_np))
        _, d2 = _signed_plane_distance(v_np, scan_vertices, scan_normals, scan_tree)
    return SubjectShape(
        params["betas"].detach().double().numpy(),
        model.gender,
        params["root"].detach().double().numpy(),
        params["body"].detach().double().numpy(),
        params["trans"].detach().double().numpy(),
        float(np.sqrt(np.mean(kp_err**2))),
        float(np.mean(np.abs(d1))),
        float(np.mean(np.abs(d2))),
        int(kp_ok.sum()),
        losses,
    )


