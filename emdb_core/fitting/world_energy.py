"""E_S2 and its gradient in one compiled pass per frame (numba), for stage 2's fast mode on the CPU.

The same objective as :meth:`~emdb_core.fitting.stage2.Stage2Problem.energies` on a fast-mode
layout, from torch operations there: λ_2D E_2D (BODY_25 keypoints from the posed joints and
landmark vertices, projected, Geman-McClure), λ_pcl E_pcl (each depth point's squared distance to
its selected triangle: the plane inside it, else the nearest edge), λ_rec E*_rec and
λ_prior E_prior. E*_rec is E_rec of the body with stage 1's root orientation and translation and
the current body pose, which is what the torch version's move of the anchors into stage 1's root
computes; it reuses stage 1's kernel (:func:`~emdb_core.fitting.sensor_energy.rec_frame`) and
gives no gradient to the root. The reverse pass is written out by hand, everything is float64, and
frames run in parallel; ``tests/test_fitting_terms.py`` holds it equal to torch autograd.

Parameters x (B, 75) = [root axis-angle (3) | body (69) [rad] | trans (3) [m]], world frame.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from emdb_core.body.openpose import BODY25_SOURCES, BODY25_VERTEX_IDS
from emdb_core.body.posed_subset import PosedSubset
from emdb_core.fitting.body_kernel import (
    as_array,
    chain_backward,
    chain_forward,
    cross,
    dot,
    matvec,
    pose_features,
    skin,
    skin_backward,
    use_torch_threads,
)
from emdb_core.fitting.inputs import SequenceInputs
from emdb_core.fitting.sensor_energy import SensorEnergy, rec_frame


@njit(cache=True, inline="always")
def _segment_sq(p, a, b, ga, gb, scale) -> float:
    """Squared distance of p (3,) to the segment a-b; adds ``scale`` times its gradient to ga, gb."""
    ab0, ab1, ab2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    t = ((p[0] - a[0]) * ab0 + (p[1] - a[1]) * ab1 + (p[2] - a[2]) * ab2) / max(ab0 * ab0 + ab1 * ab1 + ab2 * ab2,
                                                                                 1e-18)
    t = min(max(t, 0.0), 1.0)
    d0, d1, d2 = p[0] - a[0] - t * ab0, p[1] - a[1] - t * ab1, p[2] - a[2] - t * ab2
    if scale != 0.0:  # d/dt vanishes where t is inside (0, 1): d is then orthogonal to a-b
        ga[0] -= 2.0 * scale * (1.0 - t) * d0
        ga[1] -= 2.0 * scale * (1.0 - t) * d1
        ga[2] -= 2.0 * scale * (1.0 - t) * d2
        gb[0] -= 2.0 * scale * t * d0
        gb[1] -= 2.0 * scale * t * d1
        gb[2] -= 2.0 * scale * t * d2
    return d0 * d0 + d1 * d1 + d2 * d2


@njit(cache=True, inline="always")
def _point_triangle_sq(p, a, b, c, ga, gb, gc, scale, e0, e1, w, n, gn, tmp) -> float:
    """Squared distance [m²] of p (3,) to the triangle (a, b, c) as
    :func:`~emdb_core.fitting.point_mesh.point_triangle_sq` computes it; adds ``scale`` times its
    gradient to ga, gb, gc (3,). e0 ... tmp: (3,) scratch."""
    for k in range(3):
        e0[k], e1[k], w[k] = b[k] - a[k], c[k] - a[k], p[k] - a[k]
    d00, d01, d11, d20, d21 = dot(e0, e0), dot(e0, e1), dot(e1, e1), dot(w, e0), dot(w, e1)
    denom = max(d00 * d11 - d01 * d01, 1e-24)
    v = (d11 * d20 - d01 * d21) / denom
    u = (d00 * d21 - d01 * d20) / denom
    if v >= 0.0 and u >= 0.0 and v + u <= 1.0:  # the plane: (w . n)² / |n|², n = e0 x e1
        cross(e0, e1, n)
        s, q = dot(w, n), max(dot(n, n), 1e-24)
        if scale != 0.0:
            for k in range(3):
                gn[k] = scale * (2.0 * s / q * w[k] - 2.0 * s * s / (q * q) * n[k])
                tmp[k] = scale * 2.0 * s / q * n[k]  # the gradient of w = p - a
            cross(e1, gn, w)  # the gradient of e0 = b - a
            cross(gn, e0, n)  # the gradient of e1 = c - a
            for k in range(3):
                ga[k] -= tmp[k] + w[k] + n[k]
                gb[k] += w[k]
                gc[k] += n[k]
        return s * s / q
    sab = _segment_sq(p, a, b, ga, gb, 0.0)
    sbc = _segment_sq(p, b, c, gb, gc, 0.0)
    sca = _segment_sq(p, c, a, gc, ga, 0.0)
    if sab <= sbc and sab <= sca:
        return _segment_sq(p, a, b, ga, gb, scale)
    if sbc <= sca:
        return _segment_sq(p, b, c, gb, gc, scale)
    return _segment_sq(p, c, a, gc, ga, scale)


# Compiled when this module is imported (or loaded from numba's cache): x, frames, stage 1's
# sensor model and measurements (as SensorEnergy holds them), the whole body's blend data, the
# layout, the keypoint sources, the frames' data, stage 1's fit, weights, outputs.
_SIGNATURE = (
    "void(f8[:, ::1], i8[::1], "
    "i8[::1], f8[:, ::1], f8[:, ::1], i8[::1], f8[:, ::1], i8[:, ::1], f8[:, ::1], i8[::1], i8[::1], i8[:, :, ::1], "
    "i8[::1], f8[:, ::1], f8[:, :, ::1], f8[:, :, ::1], f8[:, :, :, ::1], b1[:, ::1], "
    "f8[:, ::1], i8[::1], f8[:, :, ::1], i8[:, ::1], f8[:, ::1], "
    "i8[:, ::1], i8[:, :, ::1], i8[::1], i8[::1], "
    "f8[:, :, ::1], i8[::1], f8[:, :, ::1], f8[:, :, ::1], f8[:, ::1], f8[:, ::1], "
    "f8, f8, f8, f8, f8, f8, f8, f8, "
    "f8[::1], f8[::1], f8[::1], f8[::1], f8[:, ::1])"
)


@njit(_SIGNATURE, cache=True, parallel=True, fastmath=True)
def _energy_grad(x, frames, parents, J_rest, a_v_shaped, a_feat, a_posedirs, a_w_joint, a_w_val, anchor, helper,
                 faces, n_faces, v_off, Q_off, p_em, R_em, valid, v_shaped, feat, posedirs, w_joint, w_val, ids, tri,
                 kp_source, kp_index, points, n_points, keypoints, T_cw, Kmat, x_s1, lam_2d, tau, sigma, pixel_scale,
                 lam_pcl, lam_prior, w_p, w_r, e2d, pcl, rec, prior, grad):
    """Fill the weighted terms e2d, pcl, rec, prior (B,) and grad (B, 75) of the parameters x (B, 75)
    of the sequence's frames ``frames`` (B,); see :class:`WorldEnergy`."""
    J, K, F = J_rest.shape[0], ids.shape[1], feat.shape[0]
    s2 = sigma * sigma
    for b in prange(x.shape[0]):
        t = frames[b]
        g = grad[b]
        g[:] = 0.0
        # E*_rec: stage 1's root and translation with this body pose; E_prior
        rec[b] = 0.0
        if w_p != 0.0 or w_r != 0.0:
            xs, gs = x_s1[t].copy(), np.zeros(75)
            xs[3:72] = x[b, 3:72]
            rec[b] = rec_frame(xs[:72], xs[72:], parents, J_rest, a_v_shaped, a_feat, a_posedirs, a_w_joint, a_w_val,
                               anchor, helper, faces, n_faces, v_off, Q_off, p_em[t], R_em[t], valid[t], w_p, w_r, gs)
            g[3:72] += gs[3:72]
        e_prior = 0.0
        for i in range(3, 72):
            d = x[b, i] - x_s1[t, i]
            e_prior += d * d
            g[i] += 2.0 * lam_prior * d
        prior[b] = lam_prior * e_prior
        # the layout's vertices (landmarks first) and the joints
        Rl, Rg = np.empty((J, 3, 3)), np.empty((J, 3, 3))
        Jp, At = np.empty((J, 3)), np.empty((J, 3))
        chain_forward(x[b, :72], parents, J_rest, Rl, Rg, Jp, At)
        pf = np.empty(F)
        pose_features(Rl, feat, pf)
        trans = x[b, 72:]
        vp, M, v = np.empty((K, 3)), np.empty((K, 3, 3)), np.empty((K, 3))
        for k in range(K):
            vid = ids[b, k]
            for c in range(3):
                acc = v_shaped[vid, c]
                for i in range(F):
                    acc += pf[i] * posedirs[vid, c, i]
                vp[k, c] = acc
            skin(vp[k], w_joint[vid], w_val[vid], Rg, At, trans, M[k], v[k])
        gv, gJ = np.zeros((K, 3)), np.zeros((J, 3))  # gradients of the vertices and the posed joints
        # E_2D
        X, Xc, xh, gX = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
        R_cw, t_cw = T_cw[t, :3, :3], T_cw[t, :3, 3]
        e_2d = 0.0
        for i in range(kp_source.shape[0]):
            if keypoints[t, i, 2] < tau:
                continue
            src, idx = kp_source[i], kp_index[i]
            for c in range(3):
                if src == 0:
                    X[c] = Jp[idx, c] + trans[c]
                elif src == 1:
                    X[c] = v[idx, c]
                else:  # the mid-hip: between the hips (joints 1 and 2)
                    X[c] = 0.5 * (Jp[1, c] + Jp[2, c]) + trans[c]
            matvec(R_cw, X, Xc)
            for c in range(3):
                Xc[c] += t_cw[c]
            matvec(Kmat, Xc, xh)
            z = max(xh[2], 1e-6)
            ru = (xh[0] / z - keypoints[t, i, 0]) * pixel_scale
            rv = (xh[1] / z - keypoints[t, i, 1]) * pixel_scale
            sq = ru * ru + rv * rv
            e_2d += s2 * sq / (s2 + sq)
            dsq = lam_2d * s2 * s2 / ((s2 + sq) * (s2 + sq))  # dρ/d(r²)
            gu, gw = 2.0 * dsq * ru * pixel_scale, 2.0 * dsq * rv * pixel_scale
            xh[2] = -(gu * xh[0] + gw * xh[1]) / (z * z) if xh[2] > 1e-6 else 0.0  # the gradient of xh now
            xh[0], xh[1] = gu / z, gw / z
            matvec(Kmat, xh, Xc, True)
            matvec(R_cw, Xc, gX, True)
            for c in range(3):
                if src == 0:
                    gJ[idx, c] += gX[c]
                elif src == 1:
                    gv[idx, c] += gX[c]
                else:
                    gJ[1, c] += 0.5 * gX[c]
                    gJ[2, c] += 0.5 * gX[c]
        e2d[b] = lam_2d * e_2d
        # E_pcl: the mean squared distance of the depth points to their triangles
        n = n_points[t]
        scale = lam_pcl / max(n, 1)
        e0, e1, w, nrm, gn, tmp = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
        e_pcl = 0.0
        for q in range(n):
            i0, i1, i2 = tri[b, q, 0], tri[b, q, 1], tri[b, q, 2]
            e_pcl += _point_triangle_sq(points[t, q], v[i0], v[i1], v[i2], gv[i0], gv[i1], gv[i2], scale,
                                        e0, e1, w, nrm, gn, tmp)
        pcl[b] = scale * e_pcl
        # reverse LBS, pose blend shapes and the chain
        gRg, gRl = np.zeros((J, 3, 3)), np.zeros((J, 3, 3))
        gAt, gvp = np.zeros((J, 3)), np.empty(3)
        for k in range(K):
            vid = ids[b, k]
            skin_backward(gv[k], vp[k], M[k], w_joint[vid], w_val[vid], gRg, gAt, gvp)
            for i in range(F):
                f = feat[i]
                gRl[1 + f // 9, (f % 9) // 3, f % 3] += (posedirs[vid, 0, i] * gvp[0] + posedirs[vid, 1, i] * gvp[1]
                                                         + posedirs[vid, 2, i] * gvp[2])
            for c in range(3):
                g[72 + c] += gv[k, c]
        for j in range(J):
            for c in range(3):
                g[72 + c] += gJ[j, c]
        chain_backward(x[b, :72], parents, J_rest, Rl, Rg, gRg, gAt, gJ, gRl, g)


_KEYPOINT_KIND = {"j": 0, "v": 1, "m": 2}


class WorldEnergy:
    """E_S2 of one sequence per frame on fast-mode layouts: ``(terms, grad) = energy(frames, x, ids,
    tri)`` for the sequence's frames ``frames`` (B,) at x (B, 75), each posing the vertices ``ids``
    (B, K) (the BODY_25 landmark vertices first, in :data:`BODY25_VERTEX_IDS` order) whose local
    triangles ``tri`` (B, N, 3) are its depth points' closest; ``terms`` the weighted
    {"2d", "pcl", "rec_star", "prior"} (B,), ``grad`` the gradient of their sum (B, 75).

    ``sensors`` holds stage 1's E_rec (weights λ_p, λ_r times λ_rec, or zero without E*_rec);
    ``model`` is the posed subset of all vertices for the subject's β; ``x_s1`` (T, 75) stage 1's
    parameters; ``pixel_scale`` multiplies pixel residuals into the unit of ``sigma``."""

    def __init__(self, sensors: SensorEnergy, model: PosedSubset, inputs: SequenceInputs, x_s1: np.ndarray,
                 lambda_2d: float, tau: float, sigma: float, pixel_scale: float, lambda_pcl: float,
                 lambda_prior: float, w_p: float, w_r: float) -> None:
        posedirs = as_array(model.posedirs).reshape(-1, model.ids.shape[0], 3)  # (207, V, 3)
        feat = np.flatnonzero(np.abs(posedirs).max(axis=(1, 2)) > 0)  # features that move a vertex
        weights = as_array(model.weights)
        w_joint = np.argsort(-weights, axis=1, kind="stable")[:, :max(int((weights > 0).sum(1).max()), 1)]
        self.body = (as_array(model.v_shaped), as_array(feat, np.int64),
                     as_array(posedirs[feat].transpose(1, 2, 0)), as_array(w_joint, np.int64),
                     as_array(np.take_along_axis(weights, w_joint, 1)))
        self.sensors = sensors
        self.keypoint_sources = (as_array([_KEYPOINT_KIND[k] for k, _ in BODY25_SOURCES], np.int64),
                                 as_array([i if k == "j" else 0 for k, i in BODY25_SOURCES], np.int64))
        kinds, index = self.keypoint_sources
        index[kinds == 1] = np.arange(len(BODY25_VERTEX_IDS))  # landmarks: their place in the layout
        self.data = (as_array(inputs.points_world), as_array(inputs.n_points, np.int64), as_array(inputs.keypoints),
                     as_array(inputs.T_cam_world), as_array(inputs.K), as_array(x_s1))
        self.weights = (float(lambda_2d), float(tau), float(sigma), float(pixel_scale), float(lambda_pcl),
                        float(lambda_prior), float(w_p), float(w_r))

    def __call__(self, frames: np.ndarray, x: np.ndarray, ids: np.ndarray,
                 tri: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        x = np.ascontiguousarray(x, dtype=np.float64)
        B = len(x)
        if x.shape != (B, 75) or len(frames) != B or ids.shape[0] != B or tri.shape[0] != B:
            raise ValueError(f"parameters (B, 75), frames (B,), ids (B, K), tri (B, N, 3) disagree: {x.shape}, "
                             f"{np.shape(frames)}, {ids.shape}, {tri.shape}")
        terms = {k: np.empty(B) for k in ("2d", "pcl", "rec_star", "prior")}
        grad = np.empty((B, 75))
        use_torch_threads()
        _energy_grad(x, as_array(frames, np.int64), *self.sensors.model, *self.sensors.data, *self.body,
                     as_array(ids, np.int64), as_array(tri, np.int64), *self.keypoint_sources, *self.data,
                     *self.weights, terms["2d"], terms["pcl"], terms["rec_star"], terms["prior"], grad)
        return terms, grad
