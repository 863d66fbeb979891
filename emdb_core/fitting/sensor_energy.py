"""E_S1 and its gradient in one compiled pass per frame (numba), for stage 1 on the CPU.

The same objective as :class:`~emdb_core.fitting.stage1.Stage1Problem` builds from torch
operations (axis-angle -> Rodrigues -> kinematic chain -> pose blend shapes -> LBS of the sensor
vertices -> anchor frames -> calibrated offsets -> E_rec, plus E_bp), with the reverse pass
written out by hand and both in float64. Torch's version costs about 300 small tensor operations
per evaluation, so at stage 1's sizes it is bound by their overhead; here one frame's forward and
backward is one loop body, and frames run in parallel (``numba.prange``) on the threads torch is
given. ``tests/test_fitting_terms.py`` holds it equal to the torch version, value and gradient.

Parameters x (B, 75) = [root axis-angle (3) | body (69) [rad] | trans (3) [m]], EM-local frame.
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from numba import njit, prange

from emdb_core.body.posed_subset import PosedSubset
from emdb_core.fitting.inputs import SequenceInputs
from emdb_core.fitting.terms import BOUND_HI, BOUND_INDEX, BOUND_LO
from emdb_core.sensors.virtual import AnchorSet


@njit(cache=True)
def _cross(a, b, out) -> None:
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True)
def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _matmul(A, B, out, transpose_a: bool = False, transpose_b: bool = False) -> None:
    """out (3, 3) = op(A) op(B), op the transpose where asked."""
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += (A[k, i] if transpose_a else A[i, k]) * (B[j, k] if transpose_b else B[k, j])
            out[i, j] = acc


@njit(cache=True)
def _matvec(A, v, out, transpose: bool = False) -> None:
    """out (3,) = op(A) v."""
    for i in range(3):
        out[i] = (A[0, i] * v[0] + A[1, i] * v[1] + A[2, i] * v[2]) if transpose else (
            A[i, 0] * v[0] + A[i, 1] * v[1] + A[i, 2] * v[2])


@njit(cache=True)
def _add_outer(out, a, b, scale: float) -> None:
    """out (3, 3) += scale a b^T."""
    for i in range(3):
        for j in range(3):
            out[i, j] += scale * a[i] * b[j]


@njit(cache=True)
def _skew(v, out) -> None:
    out[0, 0], out[0, 1], out[0, 2] = 0.0, -v[2], v[1]
    out[1, 0], out[1, 1], out[1, 2] = v[2], 0.0, -v[0]
    out[2, 0], out[2, 1], out[2, 2] = -v[1], v[0], 0.0


@njit(cache=True)
def _rodrigues(v, R, K, K2) -> None:
    """R (3, 3) of the axis-angle ``v`` (3,); K, K2 (3, 3) scratch."""
    th2 = _dot(v, v)
    _skew(v, K)
    _matmul(K, K, K2)
    if th2 < 1e-16:
        a, b = 1.0, 0.5
    else:
        th = np.sqrt(th2)
        a, b = np.sin(th) / th, (1.0 - np.cos(th)) / th2
    for i in range(3):
        for j in range(3):
            R[i, j] = a * K[i, j] + b * K2[i, j] + (1.0 if i == j else 0.0)


@njit(cache=True)
def _rodrigues_grad(v, R, G, out) -> None:
    """out (3,) = d<G, R(v)>/dv for R = R(v) (3, 3) and a gradient G (3, 3) with respect to R.

    With dR/dv_k = (v_k [v]x + [v x (I - R) e_k]x) R / |v|^2 (Gallego & Yezzi 2015) and
    <H, [a]x> = a . w for H = G R^T and w its axial vector (H21 - H12, H02 - H20, H10 - H01):
    out = (v (v . w) + (I - R)^T (w x v)) / |v|^2, which tends to w as v -> 0."""
    w0 = w1 = w2 = 0.0
    for m in range(3):  # H_ij = sum_m G_im R_jm
        w0 += G[2, m] * R[1, m] - G[1, m] * R[2, m]
        w1 += G[0, m] * R[2, m] - G[2, m] * R[0, m]
        w2 += G[1, m] * R[0, m] - G[0, m] * R[1, m]
    th2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    if th2 < 1e-16:
        out[0], out[1], out[2] = w0, w1, w2
        return
    vw = v[0] * w0 + v[1] * w1 + v[2] * w2
    c = (w1 * v[2] - w2 * v[1], w2 * v[0] - w0 * v[2], w0 * v[1] - w1 * v[0])  # w x v
    for k in range(3):
        out[k] = (v[k] * vw + c[k] - (R[0, k] * c[0] + R[1, k] * c[1] + R[2, k] * c[2])) / th2


# Compiled when this module is imported (or loaded from numba's cache: about 0.6 s; compiling takes
# about 40 s on 2 cores, which scripts/setup.sh does once): x, model, anchors, offsets,
# measurements, weights and bounds, outputs.
_SIGNATURE = ("void(f8[:, ::1], i8[::1], f8[:, ::1], f8[:, ::1], i8[::1], f8[:, ::1], i8[:, ::1], f8[:, ::1], "
              "i8[::1], i8[::1], i8[:, :, ::1], i8[::1], f8[:, ::1], f8[:, :, ::1], f8[:, :, ::1], f8[:, :, :, ::1], "
              "b1[:, ::1], f8, f8, f8, i8[::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[:, ::1])")


@njit(_SIGNATURE, cache=True, parallel=True, fastmath=True)
def _energy_grad(x, parents, J_rest, v_shaped, feat, posedirs, w_joint, w_val, anchor, helper, faces, n_faces,
                 v_off, Q_off, p_em, R_em, valid, w_p, w_r, w_bp, b_index, b_lo, b_hi, rec, bp, grad):
    """Fill rec (B,), bp (B,) and grad (B, 75) for the parameters x (B, 75); see the module."""
    B, J, K, S = x.shape[0], J_rest.shape[0], v_shaped.shape[0], anchor.shape[0]
    F, W = feat.shape[0], w_joint.shape[1]
    for t in prange(B):
        Rl = np.empty((J, 3, 3))
        Rg = np.empty((J, 3, 3))
        Jp = np.empty((J, 3))
        At = np.empty((J, 3))
        S1 = np.empty((3, 3))
        S2 = np.empty((3, 3))
        S3 = np.empty((3, 3))
        u = np.empty(3)
        for j in range(J):
            _rodrigues(x[t, 3 * j:3 * j + 3], Rl[j], S1, S2)
        Rg[0] = Rl[0]
        Jp[0] = J_rest[0]
        for j in range(1, J):
            p = parents[j]
            _matmul(Rg[p], Rl[j], Rg[j])
            for c in range(3):
                u[c] = J_rest[j, c] - J_rest[p, c]
            _matvec(Rg[p], u, Jp[j])
            for c in range(3):
                Jp[j, c] += Jp[p, c]
        for j in range(J):
            _matvec(Rg[j], J_rest[j], u)
            for c in range(3):
                At[j, c] = Jp[j, c] - u[c]
        # pose blend shapes: features R_local[j] - I of the body joints (only those that move a vertex)
        pf = np.empty(F)
        for i in range(F):
            f = feat[i]
            a, b = (f % 9) // 3, f % 3
            pf[i] = Rl[1 + f // 9, a, b] - (1.0 if a == b else 0.0)
        vp_flat = v_shaped.copy().reshape(3 * K)  # (3K,) so the blend is one contiguous loop per feature
        for i in range(F):
            pi = pf[i]
            for q in range(3 * K):
                vp_flat[q] += pi * posedirs[i, q]
        vp = vp_flat.reshape(K, 3)
        # LBS: each vertex's blended transform M_k, t_k
        M = np.zeros((K, 3, 3))
        v = np.empty((K, 3))
        for k in range(K):
            for c in range(3):
                v[k, c] = x[t, 72 + c]
            for m in range(W):
                j, wt = w_joint[k, m], w_val[k, m]
                for a in range(3):
                    v[k, a] += wt * At[j, a]
                    for b in range(3):
                        M[k, a, b] += wt * Rg[j, a, b]
            _matvec(M[k], vp[k], u)
            for c in range(3):
                v[k, c] += u[c]
        # sensors: anchor frame, offsets, E_rec and its reverse pass down to the vertices
        gv = np.zeros((K, 3))
        e_rec = 0.0
        n, fn, e1, e2 = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
        z, h, xx, y = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
        gx, gy, gz, gh = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
        dp, gn = np.empty(3), np.empty(3)
        for s in range(S):
            if not valid[t, s]:
                continue
            ia, ih = anchor[s], helper[s]
            n[:] = 0.0
            for f in range(n_faces[s]):
                i0, i1, i2 = faces[s, f, 0], faces[s, f, 1], faces[s, f, 2]
                for c in range(3):
                    e1[c] = v[i1, c] - v[i0, c]
                    e2[c] = v[i2, c] - v[i0, c]
                _cross(e1, e2, fn)
                for c in range(3):
                    n[c] += fn[c]
            nn = np.sqrt(_dot(n, n))
            for c in range(3):
                z[c] = n[c] / nn
                h[c] = v[ih, c] - v[ia, c]
            hz = _dot(h, z)
            for c in range(3):
                xx[c] = h[c] - hz * z[c]
            xn = np.sqrt(_dot(xx, xx))
            for c in range(3):
                xx[c] /= xn
            _cross(z, xx, y)
            for c in range(3):
                S1[c, 0], S1[c, 1], S1[c, 2] = xx[c], y[c], z[c]  # the anchor frame R_a
            _matvec(S1, v_off[s], dp)
            _matmul(S1, Q_off[s], S2)
            for a in range(3):
                dp[a] += v[ia, a] - p_em[t, s, a]
                for b in range(3):
                    S2[a, b] -= R_em[t, s, a, b]
            e_rec += w_p * _dot(dp, dp) + w_r * np.sum(S2 * S2)
            # gradient with respect to R_a: 2 w_r (R_v - R_em) Q^T + g_p v_off^T
            _matmul(S2, Q_off[s], S3, False, True)
            for a in range(3):
                gv[ia, a] += 2.0 * w_p * dp[a]
                for b in range(3):
                    S3[a, b] = 2.0 * w_r * S3[a, b] + 2.0 * w_p * dp[a] * v_off[s, b]
            for c in range(3):
                gx[c], gy[c], gz[c] = S3[c, 0], S3[c, 1], S3[c, 2]
            _cross(xx, gy, e1)  # y = z x x
            _cross(gy, z, e2)
            for c in range(3):
                gz[c] += e1[c]
                gx[c] += e2[c]
            gxx = _dot(gx, xx)
            for c in range(3):  # x = xp / |xp|, then xp = h - (h.z) z
                gx[c] = (gx[c] - gxx * xx[c]) / xn
            gxz = _dot(gx, z)
            for c in range(3):
                gh[c] = gx[c] - gxz * z[c]
                gz[c] += -gxz * h[c] - hz * gx[c]
            gzz = _dot(gz, z)
            for c in range(3):  # z = n / |n|
                gn[c] = (gz[c] - gzz * z[c]) / nn
            for f in range(n_faces[s]):
                i0, i1, i2 = faces[s, f, 0], faces[s, f, 1], faces[s, f, 2]
                for c in range(3):
                    e1[c] = v[i2, c] - v[i0, c]
                    e2[c] = v[i1, c] - v[i0, c]
                _cross(e1, gn, fn)  # d/d(v1 - v0) of (v1 - v0) x (v2 - v0)
                _cross(gn, e2, u)  # d/d(v2 - v0)
                for c in range(3):
                    gv[i1, c] += fn[c]
                    gv[i2, c] += u[c]
                    gv[i0, c] -= fn[c] + u[c]
            for c in range(3):
                gv[ih, c] += gh[c]
                gv[ia, c] -= gh[c]
        rec[t] = e_rec
        # reverse LBS, pose blend shapes and the chain
        gRg = np.zeros((J, 3, 3))
        gJp = np.zeros((J, 3))  # the gradient of A_t first, then of the posed joints
        gvp = np.empty((K, 3))
        for k in range(K):
            for m in range(W):
                j, wt = w_joint[k, m], w_val[k, m]
                for a in range(3):
                    gJp[j, a] += wt * gv[k, a]
                    for b in range(3):
                        gRg[j, a, b] += wt * gv[k, a] * vp[k, b]
            _matvec(M[k], gv[k], gvp[k], True)
        for j in range(J):  # A_t = J_posed - R_global J_rest
            _add_outer(gRg[j], gJp[j], J_rest[j], -1.0)
        gRl = np.zeros((J, 3, 3))
        for j in range(J - 1, 0, -1):
            p = parents[j]
            _matmul(Rg[p], gRg[j], S1, True)
            _matmul(gRg[j], Rl[j], S2, False, True)
            for c in range(3):
                u[c] = J_rest[j, c] - J_rest[p, c]
            for a in range(3):
                gJp[p, a] += gJp[j, a]
                for b in range(3):
                    gRl[j, a, b] += S1[a, b]
                    gRg[p, a, b] += S2[a, b] + gJp[j, a] * u[b]
        gRl[0] += gRg[0]
        gvp_flat = gvp.reshape(3 * K)
        for i in range(F):
            f = feat[i]
            acc = 0.0
            for q in range(3 * K):
                acc += posedirs[i, q] * gvp_flat[q]
            gRl[1 + f // 9, (f % 9) // 3, f % 3] += acc
        for j in range(J):
            _rodrigues_grad(x[t, 3 * j:3 * j + 3], Rl[j], gRl[j], u)
            for c in range(3):
                grad[t, 3 * j + c] = u[c]
        for c in range(3):
            acc = 0.0
            for k in range(K):
                acc += gv[k, c]
            grad[t, 72 + c] = acc
        # E_bp: squared excess of the joint-angle box
        e_bp = 0.0
        for i in range(b_index.shape[0]):
            xi = x[t, 3 + b_index[i]]
            d = min(xi - b_lo[i], 0.0) + max(xi - b_hi[i], 0.0)
            e_bp += d * d
            grad[t, 3 + b_index[i]] += 2.0 * w_bp * d
        bp[t] = w_bp * e_bp


class SensorEnergy:
    """E_S1 of one sequence's measurements, per frame: ``(rec, bp, grad) = energy(x)`` for x
    (B, 75), the weighted terms λ_rec E_rec and λ_bp E_bp (B,) and the gradient of their sum
    (B, 75), all float64.

    ``subset`` poses ``anchors.vertex_ids`` (one subset for all frames) for the subject's β; the
    first S anchors are the sensors of ``inputs`` (its ``p_em`` (B, S, 3) [m], ``R_em``
    (B, S, 3, 3), ``valid`` (B, S) and skin-to-sensor offsets ``v_offset`` (S, 3) [m],
    ``Q_offset`` (S, 3, 3))."""

    def __init__(self, subset: PosedSubset, anchors: AnchorSet, inputs: SequenceInputs, lambda_p: float,
                 lambda_r: float, lambda_rec: float, lambda_bp: float) -> None:
        if subset.ids.dim() != 1:
            raise ValueError("the compiled E_S1 needs one vertex subset for all frames")
        parents = _array(subset.parents, np.int64)
        if np.any(parents[1:] >= np.arange(1, len(parents))):
            raise ValueError("the kinematic tree must list every joint after its parent")
        K, S = subset.ids.shape[0], inputs.p_em.shape[1]
        posedirs = _array(subset.posedirs).reshape(-1, 3 * K)  # (207, 3K)
        feat = _array(np.flatnonzero(np.abs(posedirs).max(axis=1) > 0), np.int64)  # features that move a vertex
        weights = _array(subset.weights)
        w_joint = np.argsort(-weights, axis=1, kind="stable")[:, :max(int((weights > 0).sum(1).max()), 1)]
        faces_mask = _array(anchors.faces_mask[:S], np.bool_)
        if np.any(faces_mask[:, 1:] & ~faces_mask[:, :-1]):
            raise ValueError("each anchor's faces must come first in faces_mask")
        self._model = (parents, _array(subset.J_rest), _array(subset.v_shaped), feat, _array(posedirs[feat]),
                       _array(w_joint, np.int64),
                       _array(np.take_along_axis(weights, w_joint, 1)), _array(anchors.anchor_local[:S], np.int64),
                       _array(anchors.helper_local[:S], np.int64), _array(anchors.faces_local[:S], np.int64),
                       _array(faces_mask.sum(1), np.int64), _array(inputs.v_offset), _array(inputs.Q_offset))
        self._data = (_array(inputs.p_em), _array(inputs.R_em), _array(inputs.valid, np.bool_))
        self._weights = (lambda_rec * lambda_p, lambda_rec * lambda_r, float(lambda_bp),
                         _array(BOUND_INDEX, np.int64), _array(BOUND_LO), _array(BOUND_HI))

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 75 or len(x) != len(self._data[0]):
            raise ValueError(f"parameters must be ({len(self._data[0])}, 75), got {x.shape}")
        B = len(x)
        rec, bp, grad = np.empty(B), np.empty(B), np.empty((B, 75))
        numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))
        _energy_grad(x, *self._model, *self._data, *self._weights, rec, bp, grad)
        return rec, bp, grad

    def objective(self, x: torch.Tensor) -> torch.Tensor:
        """E_S1 per frame (B,) of x (B, 75) as a torch function, differentiable through autograd."""
        return _TorchObjective.apply(x, self)


def _array(a, dtype=np.float64) -> np.ndarray:
    """``a`` (a tensor or array-like) as a contiguous numpy array of ``dtype``."""
    return np.ascontiguousarray(a.detach().cpu().numpy() if torch.is_tensor(a) else a, dtype=dtype)


class _TorchObjective(torch.autograd.Function):
    """E_S1 (B,) as a torch function of x (B, 75) whose backward is the kernel's own gradient."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, energy: SensorEnergy) -> torch.Tensor:
        rec, bp, grad = energy(x.detach().cpu().numpy())
        ctx.save_for_backward(torch.as_tensor(grad, dtype=x.dtype, device=x.device))
        return torch.as_tensor(rec + bp, dtype=x.dtype, device=x.device)

    @staticmethod
    def backward(ctx, grad_f: torch.Tensor):
        (grad,) = ctx.saved_tensors
        return grad_f[:, None] * grad, None
