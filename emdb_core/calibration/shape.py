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
    iters: tuple[int, int] = (150, 250),
    n_scan_points: int = 20000,
    seed: int = 0,
    log: Callable[[str], None] = lambda _: None,
) -> SubjectShape:
    """Fit β (and the A-pose) to a scan (V, 3) with normals and triangulated BODY_25 ``kp3d`` (25, 3);
    ``log`` gets a line after the keypoint phase and every 50 steps of the surface phase."""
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

    opt = torch.optim.Adam(params.values(), lr=0.02)
    for _ in range(iters[0]):
        opt.zero_grad()
        _, kp = posed()
        loss = e_j(kp, kp_t, kp_w) * 100 + priors()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    log(f"shape registration: keypoint phase done ({iters[0]} steps, loss {losses[-1]:.4g})")
    opt = torch.optim.Adam(params.values(), lr=0.005)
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
        loss = e_s(d_s2m, d_m2s, inside_weight) + e_j(kp, kp_t, kp_w) * 10 + priors()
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


