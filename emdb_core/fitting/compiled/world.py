"""E_S2 and its gradient in one compiled pass per frame (numba), for stage 2's fast mode on the CPU.

The same objective as :class:`~emdb_core.fitting.stage2.TorchWorldEnergy` on a fast-mode
layout, from torch operations there: λ_2D E_2D (BODY_25 keypoints from the posed joints and
landmark vertices, projected, Geman-McClure), λ_pcl E_pcl (each depth point's squared distance to
its selected triangle: the plane inside it, else the nearest edge), λ_rec E*_rec and
λ_prior E_prior. E*_rec is E_rec of the body with stage 1's root orientation and translation and
the current body pose, which is what the torch version's move of the anchors into stage 1's root
computes; it reuses stage 1's kernel (:func:`~.sensor.rec_frame`) and gives no gradient to the
root. The reverse pass is written out by hand, everything is float64, and frames run in parallel;
``tests/unit/test_fitting_terms.py`` holds it equal to torch autograd.

Parameters x (B, 75) = [root axis-angle (3) | body (69) [rad] | trans (3) [m]], world frame.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange, types

from emdb_core.body.openpose import BODY25_SOURCES, BODY25_VERTEX_IDS
from emdb_core.body.posed_subset import PosedSubset
from emdb_core.fitting.compiled.body import (
    blend_record,
    cross,
    dot,
    matvec,
    pose_vertices,
    unpose_vertices,
    use_torch_threads,
)
from emdb_core.fitting.compiled.records import (
    Blend,
    Chain,
    Keypoints,
    Layout,
    Measurements,
    SensorModel,
    Stage2Out,
    WorldData,
    WorldWeights,
    build,
    numba_type,
)
from emdb_core.fitting.compiled.sensor import CompiledSensorEnergy, rec_frame
from emdb_core.fitting.evaluator import N_PARAMS, BoundEnergy
from emdb_core.fitting.inputs import SequenceInputs
from emdb_core.fitting.point_mesh import sparse_layout

MIN_DEPTH = 1e-6  # [m] in front of the camera: nearer points project as if there (no division by zero)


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


@njit(cache=True, inline="always")
def rec_star_and_prior(x, x_s1, chain, blend, sm, p_em, R_em, valid, w, grad):
    """E*_rec and λ_prior E_prior of one frame's parameters x (75,) against stage 1's x_s1 (75,):
    E_rec of stage 1's root and translation with this body pose, and the squared distance of the
    body pose from stage 1's; adds their gradients (body pose only) to grad (75,)."""
    rec = 0.0
    if w.w_p != 0.0 or w.w_r != 0.0:
        xs, gs = x_s1.copy(), np.zeros(N_PARAMS)
        xs[3:72] = x[3:72]
        rec = rec_frame(xs[:72], xs[72:], chain, blend, sm, p_em, R_em, valid, w, gs)
        grad[3:72] += gs[3:72]
    e_prior = 0.0
    for i in range(3, 72):
        d = x[i] - x_s1[i]
        e_prior += d * d
        grad[i] += 2.0 * w.lam_prior * d
    return rec, w.lam_prior * e_prior


@njit(cache=True, inline="always")
def _keypoint_position(kind, index, Jp, v, trans, X) -> None:
    """X (3,): the BODY_25 keypoint of ``kind`` and ``index`` (:class:`~.records.Keypoints`)."""
    for c in range(3):
        if kind == 0:
            X[c] = Jp[index, c] + trans[c]
        elif kind == 1:
            X[c] = v[index, c]
        else:  # the mid-hip: between the hips (joints 1 and 2)
            X[c] = 0.5 * (Jp[1, c] + Jp[2, c]) + trans[c]


@njit(cache=True, inline="always")
def _keypoint_backward(kind, index, gX, gJp, gv) -> None:
    """Reverse of :func:`_keypoint_position` for the gradient gX (3,) of the keypoint."""
    for c in range(3):
        if kind == 0:
            gJp[index, c] += gX[c]
        elif kind == 1:
            gv[index, c] += gX[c]
        else:
            gJp[1, c] += 0.5 * gX[c]
            gJp[2, c] += 0.5 * gX[c]


@njit(cache=True)
def keypoint_term(t, data, kp, w, Jp, v, trans, gJp, gv) -> float:
    """Σ ρ of frame t's confident keypoints' reprojection residuals (unit of σ) for the posed
    joints Jp (J, 3) (without ``trans``) and vertices v (K, 3); adds λ_2D times its gradient to
    gJp and gv."""
    X, Xc, xh, gX = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    R_cw, t_cw = data.T_cw[t, :3, :3], data.T_cw[t, :3, 3]
    s2 = w.sigma * w.sigma
    e = 0.0
    for i in range(kp.kind.shape[0]):
        if data.keypoints[t, i, 2] < w.tau:
            continue
        _keypoint_position(kp.kind[i], kp.index[i], Jp, v, trans, X)
        matvec(R_cw, X, Xc)
        for c in range(3):
            Xc[c] += t_cw[c]
        matvec(data.K, Xc, xh)
        z = max(xh[2], MIN_DEPTH)
        ru = (xh[0] / z - data.keypoints[t, i, 0]) * w.pixel_scale
        rv = (xh[1] / z - data.keypoints[t, i, 1]) * w.pixel_scale
        sq = ru * ru + rv * rv
        e += s2 * sq / (s2 + sq)
        dsq = w.lam_2d * s2 * s2 / ((s2 + sq) * (s2 + sq))  # dρ/d(r²)
        gu, gw = 2.0 * dsq * ru * w.pixel_scale, 2.0 * dsq * rv * w.pixel_scale
        xh[2] = -(gu * xh[0] + gw * xh[1]) / (z * z) if xh[2] > MIN_DEPTH else 0.0  # the gradient of xh now
        xh[0], xh[1] = gu / z, gw / z
        matvec(data.K, xh, Xc, True)
        matvec(R_cw, Xc, gX, True)
        _keypoint_backward(kp.kind[i], kp.index[i], gX, gJp, gv)
    return e


@njit(cache=True)
def depth_term(t, tri, data, w, v, gv) -> float:
    """The mean squared distance [m²] of frame t's depth points to their triangles ``tri``
    (N, 3) of the posed vertices v (K, 3); adds λ_pcl times its gradient to gv."""
    n = data.n_points[t]
    scale = w.lam_pcl / max(n, 1)
    e0, e1, d, nrm, gn, tmp = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    e = 0.0
    for q in range(n):
        i0, i1, i2 = tri[q, 0], tri[q, 1], tri[q, 2]
        e += _point_triangle_sq(data.points[t, q], v[i0], v[i1], v[i2], gv[i0], gv[i1], gv[i2], scale,
                                e0, e1, d, nrm, gn, tmp)
    return e / max(n, 1)


_SIGNATURE = types.void(types.float64[:, ::1], *map(numba_type, (
    Chain, Blend, SensorModel, Measurements, Blend, Keypoints, WorldData, WorldWeights, Layout, Stage2Out)))


@njit(_SIGNATURE, cache=True, parallel=True, fastmath=True)
def _energy_grad(x, chain, anchor_blend, sm, em, body, kp, data, w, layout, out):
    """Fill ``out`` for the parameters x (B, 75) of the frames of ``layout``; see
    :class:`CompiledWorldEnergy`."""
    e2d, pcl, rec_star, prior, grad = out  # numba's parallel loop loses writes through a record's field
    for b in prange(x.shape[0]):
        t = layout.frames[b]
        g = grad[b]
        g[:] = 0.0
        rec_star[b], prior[b] = rec_star_and_prior(x[b], data.x_s1[t], chain, anchor_blend, sm, em.p_em[t],
                                                   em.R_em[t], em.valid[t], w, g)
        trans = x[b, 72:]
        v, Rl, Rg, Jp, vp, M = pose_vertices(x[b, :72], trans, chain, body, layout.ids[b])
        gv, gJp = np.zeros(v.shape), np.zeros(Jp.shape)
        e2d[b] = w.lam_2d * keypoint_term(t, data, kp, w, Jp, v, trans, gJp, gv)
        pcl[b] = w.lam_pcl * depth_term(t, layout.tri[b], data, w, v, gv)
        unpose_vertices(x[b, :72], chain, body, layout.ids[b], Rl, Rg, vp, M, gv, gJp, g)


_KEYPOINT_KIND = {"j": 0, "v": 1, "m": 2}


def keypoint_record() -> Keypoints:
    """Where the BODY_25 keypoints come from, the landmark vertices first in the layout."""
    kind = np.array([_KEYPOINT_KIND[k] for k, _ in BODY25_SOURCES])
    index = np.array([i if k == "j" else 0 for k, i in BODY25_SOURCES])
    index[kind == 1] = np.arange(len(BODY25_VERTEX_IDS))  # landmarks: their place in the layout
    return build(Keypoints, kind=kind, index=index)


class CompiledWorldEnergy:
    """E_S2 of one sequence's frames on fast-mode layouts (the :class:`~emdb_core.fitting.
    evaluator.LayoutEnergy` interface, float64 numpy).

    ``sensors`` holds stage 1's sensors and measurements (its weights are not used); ``model`` is
    the posed subset of all vertices for the subject's β, ``faces`` (F, 3) its triangles;
    ``x_s1`` (T, 75) stage 1's parameters; ``pixel_scale`` multiplies pixel residuals into the
    unit of ``sigma``; ``w_p``, ``w_r`` E*_rec's weights (λ_rec included; zero without E*_rec)."""

    def __init__(self, sensors: CompiledSensorEnergy, model: PosedSubset, faces: np.ndarray, inputs: SequenceInputs,
                 x_s1: np.ndarray, lambda_2d: float, tau: float, sigma: float, pixel_scale: float,
                 lambda_pcl: float, lambda_prior: float, w_p: float, w_r: float) -> None:
        self.sensors, self.faces = sensors, faces
        self.body = blend_record(model)
        self.keypoints = keypoint_record()
        self.data = build(WorldData, points=inputs.points_world, n_points=inputs.n_points,
                          keypoints=inputs.keypoints, T_cw=inputs.T_cam_world, K=inputs.K, x_s1=x_s1)
        self.weights = build(WorldWeights, lam_2d=lambda_2d, tau=tau, sigma=sigma, pixel_scale=pixel_scale,
                             lam_pcl=lambda_pcl, lam_prior=lambda_prior, w_p=w_p, w_r=w_r)

    def terms(self, frames: np.ndarray, x: np.ndarray, ids: np.ndarray,
              tri: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """The weighted terms {"2d", "pcl", "rec_star", "prior"} (B,) and the gradient of their sum
        (B, 75) of the sequence's frames ``frames`` (B,) at x (B, 75), each posing the vertices
        ``ids`` (B, K) (the BODY_25 landmark vertices first, in :data:`BODY25_VERTEX_IDS` order)
        whose local triangles ``tri`` (B, N, 3) are its depth points' closest."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        B = len(x)
        if x.shape != (B, N_PARAMS) or len(frames) != B or ids.shape[0] != B or tri.shape[0] != B:
            raise ValueError(f"parameters (B, 75), frames (B,), ids (B, K), tri (B, N, 3) disagree: {x.shape}, "
                             f"{np.shape(frames)}, {ids.shape}, {tri.shape}")
        out = Stage2Out(np.empty(B), np.empty(B), np.empty(B), np.empty(B), np.empty((B, N_PARAMS)))
        s = self.sensors
        use_torch_threads()
        _energy_grad(x, s.chain, s.blend, s.sensors, s.data, self.body, self.keypoints, self.data, self.weights,
                     build(Layout, frames=frames, ids=ids, tri=tri), out)
        return {"2d": out.e2d, "pcl": out.pcl, "rec_star": out.rec_star, "prior": out.prior}, out.grad

    def start(self, x: np.ndarray) -> np.ndarray:
        return np.array(x, dtype=np.float64)

    def on_layout(self, frames: slice, face_ids: np.ndarray) -> BoundEnergy:
        ids, tri = sparse_layout(self.faces, face_ids, BODY25_VERTEX_IDS)
        index = np.arange(frames.start, frames.stop)

        def value_and_grad(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            terms, grad = self.terms(index, x, ids, tri)
            return sum(terms.values()), grad

        return BoundEnergy(self.start, value_and_grad)
