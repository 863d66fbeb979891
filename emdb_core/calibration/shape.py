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
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from emdb_core.body.model import BodyModel
from emdb_core.body.openpose import body25_from_body
from emdb_core.geometry.triangulation import projection_matrix, triangulate
from emdb_core.io.studio import StudioCamera

A_POSE_SHOULDER_RAD = 0.8


@dataclass
class ShapeFit:
    """Registered ``betas`` (10,), pose (``poses_root`` (3,), ``poses_body`` (69,), ``trans`` (3,)),
    residuals: keypoint RMS [m], scan-to-model and model-to-scan mean |distance| [m], and the loss
    per iteration."""

    betas: np.ndarray
    poses_root: np.ndarray
    poses_body: np.ndarray
    trans: np.ndarray
    keypoint_rms_m: float
    scan_to_model_m: float
    model_to_scan_m: float
    n_keypoints: int
    losses: list[float]


def triangulate_keypoints(cameras: list[StudioCamera], keypoints: list[np.ndarray], min_conf: float = 0.3) -> np.ndarray:
    """BODY_25 points (25, 3) from one detection (25, 3) per camera (NaN where < 2 views)."""
    P = np.stack([projection_matrix(c.K, c.T_cam_world) for c in cameras])
    uv = np.stack([k[:, :2] for k in keypoints])
    w = np.stack([np.where(k[:, 2] >= min_conf, k[:, 2], 0.0) for k in keypoints])
    return triangulate(P, uv, w)[0]


def _gm(x2: torch.Tensor, sigma2: float) -> torch.Tensor:
    """Geman-McClure of squared residuals."""
    return x2 / (x2 + sigma2)


def _signed_plane_distance(points: np.ndarray, surface: np.ndarray, normals: np.ndarray,
                           tree: cKDTree) -> tuple[np.ndarray, np.ndarray]:
    _, idx = tree.query(points)
    return idx, np.einsum("ij,ij->i", points - surface[idx], normals[idx])


def register_shape(model: BodyModel, scan_vertices: np.ndarray, scan_normals: np.ndarray, kp3d: np.ndarray,
                   clothing_m: float = 0.004, inside_weight: float = 5.0, iters: tuple[int, int] = (150, 250),
                   n_scan_points: int = 20000, seed: int = 0, log: Callable[[str], None] = lambda _: None) -> ShapeFit:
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
        n = torch.zeros_like(v).index_add_(0, faces[:, 0], fn).index_add_(0, faces[:, 1], fn).index_add_(0, faces[:, 2], fn)
        return torch.nn.functional.normalize(n, dim=1)

    def keypoint_term(kp: torch.Tensor) -> torch.Tensor:
        return ((kp - kp_t) ** 2).sum(-1).mul(kp_w).sum() / kp_w.sum()

    def priors() -> torch.Tensor:
        return 1e-3 * (params["betas"] ** 2).sum() + 1e-2 * ((params["body"] - body_init) ** 2).sum()

    opt = torch.optim.Adam(params.values(), lr=0.02)
    for _ in range(iters[0]):
        opt.zero_grad()
        _, kp = posed()
        loss = keypoint_term(kp) * 100 + priors()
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
        w_s2m = torch.where(d_s2m < 0, inside_weight, 1.0)
        w_m2s = torch.where(d_m2s > 0, inside_weight, 1.0)
        e_s = (w_s2m * _gm(d_s2m ** 2, 0.01 ** 2)).mean() + (w_m2s * _gm(d_m2s ** 2, 0.01 ** 2)).mean()
        loss = e_s + keypoint_term(kp) * 10 + priors()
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
    return ShapeFit(params["betas"].detach().double().numpy(), params["root"].detach().double().numpy(),
                    params["body"].detach().double().numpy(), params["trans"].detach().double().numpy(),
                    float(np.sqrt(np.mean(kp_err ** 2))), float(np.mean(np.abs(d1))), float(np.mean(np.abs(d2))),
                    int(kp_ok.sum()), losses)


def tpose_vertex_error(model: BodyModel, betas_a: np.ndarray, betas_b: np.ndarray) -> float:
    """Mean per-vertex distance [m] of two shapes in the T-pose, pelvis-aligned."""
    va, vb = model.rest_vertices(betas_a), model.rest_vertices(betas_b)
    J = model.J_regressor.cpu().numpy()
    va, vb = va - J[0] @ va, vb - J[0] @ vb
    return float(np.linalg.norm(va - vb, axis=1).mean())
