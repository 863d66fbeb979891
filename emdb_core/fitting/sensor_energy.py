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

import numpy as np
import torch
from numba import njit, prange

from emdb_core.body.posed_subset import PosedSubset
from emdb_core.fitting.body_kernel import (
    as_array,
    chain_backward,
    chain_forward,
    cross,
    dot,
    matmul,
    matvec,
    pose_features,
    rodrigues,
    rodrigues_grad,
    skin,
    skin_backward,
    use_torch_threads,
)
from emdb_core.fitting.inputs import SequenceInputs
from emdb_core.fitting.terms import BOUND_AXES, BOUND_HI, BOUND_INDEX, BOUND_LO
from emdb_core.sensors.virtual import AnchorSet


@njit(cache=True)
def rec_frame(pose, trans, parents, J_rest, v_shaped, feat, posedirs, w_joint, w_val, anchor, helper, faces,
              n_faces, v_off, Q_off, p_em, R_em, valid, w_p, w_r, grad) -> float:
    """E_rec (weights w_p, w_r) of one frame at the axis-angles ``pose`` (3J,) [rad] and ``trans``
    (3,) [m], from its measurements p_em (S, 3), R_em (S, 3, 3) and valid (S,); adds its gradient
    to grad (3J + 3,) = [pose | trans]. Model arrays as :class:`SensorEnergy` holds them."""
    J, K, S = J_rest.shape[0], v_shaped.shape[0], anchor.shape[0]
    F = feat.shape[0]
    Rl, Rg = np.empty((J, 3, 3)), np.empty((J, 3, 3))
    Jp, At = np.empty((J, 3)), np.empty((J, 3))
    chain_forward(pose, parents, J_rest, Rl, Rg, Jp, At)
    pf = np.empty(F)
    pose_features(Rl, feat, pf)
    vp_flat = v_shaped.copy().reshape(3 * K)  # (3K,) so the blend is one contiguous loop per feature
    for i in range(F):
        pi = pf[i]
        for q in range(3 * K):
            vp_flat[q] += pi * posedirs[i, q]
    vp = vp_flat.reshape(K, 3)
    M, v = np.empty((K, 3, 3)), np.empty((K, 3))
    for k in range(K):
        skin(vp[k], w_joint[k], w_val[k], Rg, At, trans, M[k], v[k])
    # sensors: anchor frame, offsets, E_rec and its reverse pass down to the vertices
    gv = np.zeros((K, 3))
    e_rec = 0.0
    S1, S2, S3 = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    n, fn, e1, e2, u = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    z, h, xx, y = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    gx, gy, gz, gh = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    dp, gn = np.empty(3), np.empty(3)
    for s in range(S):
        if not valid[s]:
            continue
        ia, ih = anchor[s], helper[s]
        n[:] = 0.0
        for f in range(n_faces[s]):
            i0, i1, i2 = faces[s, f, 0], faces[s, f, 1], faces[s, f, 2]
            for c in range(3):
                e1[c] = v[i1, c] - v[i0, c]
                e2[c] = v[i2, c] - v[i0, c]
            cross(e1, e2, fn)
            for c in range(3):
                n[c] += fn[c]
        nn = np.sqrt(dot(n, n))
        for c in range(3):
            z[c] = n[c] / nn
            h[c] = v[ih, c] - v[ia, c]
        hz = dot(h, z)
        for c in range(3):
            xx[c] = h[c] - hz * z[c]
        xn = np.sqrt(dot(xx, xx))
        for c in range(3):
            xx[c] /= xn
        cross(z, xx, y)
        for c in range(3):
            S1[c, 0], S1[c, 1], S1[c, 2] = xx[c], y[c], z[c]  # the anchor frame R_a
        matvec(S1, v_off[s], dp)
        matmul(S1, Q_off[s], S2)
        for a in range(3):
            dp[a] += v[ia, a] - p_em[s, a]
            for b in range(3):
                S2[a, b] -= R_em[s, a, b]
        e_rec += w_p * dot(dp, dp) + w_r * np.sum(S2 * S2)
        # gradient with respect to R_a: 2 w_r (R_v - R_em) Q^T + g_p v_off^T
        matmul(S2, Q_off[s], S3, False, True)
        for a in range(3):
            gv[ia, a] += 2.0 * w_p * dp[a]
            for b in range(3):
                S3[a, b] = 2.0 * w_r * S3[a, b] + 2.0 * w_p * dp[a] * v_off[s, b]
        for c in range(3):
            gx[c], gy[c], gz[c] = S3[c, 0], S3[c, 1], S3[c, 2]
        cross(xx, gy, e1)  # y = z x x
        cross(gy, z, e2)
        for c in range(3):
            gz[c] += e1[c]
            gx[c] += e2[c]
        gxx = dot(gx, xx)
        for c in range(3):  # x = xp / |xp|, then xp = h - (h.z) z
            gx[c] = (gx[c] - gxx * xx[c]) / xn
        gxz = dot(gx, z)
        for c in range(3):
            gh[c] = gx[c] - gxz * z[c]
            gz[c] += -gxz * h[c] - hz * gx[c]
        gzz = dot(gz, z)
        for c in range(3):  # z = n / |n|
            gn[c] = (gz[c] - gzz * z[c]) / nn
        for f in range(n_faces[s]):
            i0, i1, i2 = faces[s, f, 0], faces[s, f, 1], faces[s, f, 2]
            for c in range(3):
                e1[c] = v[i2, c] - v[i0, c]
                e2[c] = v[i1, c] - v[i0, c]
            cross(e1, gn, fn)  # d/d(v1 - v0) of (v1 - v0) x (v2 - v0)
            cross(gn, e2, u)  # d/d(v2 - v0)
            for c in range(3):
                gv[i1, c] += fn[c]
                gv[i2, c] += u[c]
                gv[i0, c] -= fn[c] + u[c]
        for c in range(3):
            gv[ih, c] += gh[c]
            gv[ia, c] -= gh[c]
    # reverse LBS, pose blend shapes and the chain
    gRg, gRl = np.zeros((J, 3, 3)), np.zeros((J, 3, 3))
    gAt, gJp = np.zeros((J, 3)), np.zeros((J, 3))
    gvp = np.empty((K, 3))
    for k in range(K):
        skin_backward(gv[k], vp[k], M[k], w_joint[k], w_val[k], gRg, gAt, gvp[k])
        for c in range(3):
            grad[3 * J + c] += gv[k, c]
    gvp_flat = gvp.reshape(3 * K)
    for i in range(F):
        f = feat[i]
        acc = 0.0
        for q in range(3 * K):
            acc += posedirs[i, q] * gvp_flat[q]
        gRl[1 + f // 9, (f % 9) // 3, f % 3] += acc
    chain_backward(pose, parents, J_rest, Rl, Rg, gRg, gAt, gJp, gRl, grad)
    return e_rec


@njit(cache=True, inline="always")
def _excess(angle, lo, hi) -> float:
    return min(angle - lo, 0.0) + max(angle - hi, 0.0)


@njit(cache=True)
def bp_frame(pose, index, axes, lo, hi, w_bp, grad) -> float:
    """E_bp (weight w_bp) of one frame's body pose (69,) [rad]: the squared excess of each joint's
    anatomical angles (:func:`emdb_core.fitting.terms.anatomical_angles`) over ``lo``/``hi`` (J, 3),
    the joint's first column ``index`` (J,) and basis ``axes`` (J, 3, 3); adds its gradient to
    grad (69,). With M = Aᵀ R A the angles are atan2(M21, M11), asin(-M01), atan2(M02, M00), and
    the gradient reaches R as A (dE/dM) Aᵀ."""
    work = np.empty((6, 3, 3))
    R, AR, M, GM, AG, G = work[0], work[1], work[2], work[3], work[4], work[5]
    e = 0.0
    for i in range(index.shape[0]):
        v = pose[index[i]:index[i] + 3]
        A = axes[i]
        rodrigues(v, R)
        matmul(A, R, AR, transpose_a=True)
        matmul(AR, A, M)
        r0, r2 = M[1, 1] ** 2 + M[2, 1] ** 2, M[0, 0] ** 2 + M[0, 2] ** 2
        s = min(max(-M[0, 1], -1.0 + 1e-7), 1.0 - 1e-7)
        d0 = _excess(np.arctan2(M[2, 1], M[1, 1]), lo[i, 0], hi[i, 0])
        d1 = _excess(np.arcsin(s), lo[i, 1], hi[i, 1])
        d2 = _excess(np.arctan2(M[0, 2], M[0, 0]), lo[i, 2], hi[i, 2])
        if d0 == 0.0 and d1 == 0.0 and d2 == 0.0:
            continue
        e += d0 * d0 + d1 * d1 + d2 * d2
        GM[:] = 0.0
        GM[2, 1], GM[1, 1] = 2.0 * d0 * M[1, 1] / r0, -2.0 * d0 * M[2, 1] / r0
        GM[0, 1] = -2.0 * d1 / np.sqrt(1.0 - s * s) if abs(M[0, 1]) < 1.0 - 1e-7 else 0.0
        GM[0, 2], GM[0, 0] = 2.0 * d2 * M[0, 0] / r2, -2.0 * d2 * M[0, 2] / r2
        matmul(A, GM, AG)
        matmul(AG, A, G, transpose_b=True)
        G *= w_bp
        rodrigues_grad(v, R, G, grad[index[i]:index[i] + 3])
    return w_bp * e


# Compiled when this module is imported (or loaded from numba's cache: about 0.6 s; compiling takes
# about 25 s on 2 cores, which scripts/setup.sh does once): x, model, anchors, offsets,
# measurements, weights and bounds, outputs.
_SIGNATURE = ("void(f8[:, ::1], i8[::1], f8[:, ::1], f8[:, ::1], i8[::1], f8[:, ::1], i8[:, ::1], f8[:, ::1], "
              "i8[::1], i8[::1], i8[:, :, ::1], i8[::1], f8[:, ::1], f8[:, :, ::1], f8[:, :, ::1], f8[:, :, :, ::1], "
              "b1[:, ::1], f8, f8, f8, i8[::1], f8[:, :, ::1], f8[:, ::1], f8[:, ::1], f8[::1], f8[::1], f8[:, ::1])")


@njit(_SIGNATURE, cache=True, parallel=True, fastmath=True)
def _energy_grad(x, parents, J_rest, v_shaped, feat, posedirs, w_joint, w_val, anchor, helper, faces, n_faces,
                 v_off, Q_off, p_em, R_em, valid, w_p, w_r, w_bp, b_index, b_axes, b_lo, b_hi, rec, bp, grad):
    """Fill rec (B,), bp (B,) and grad (B, 75) for the parameters x (B, 75); see the module."""
    for t in prange(x.shape[0]):
        grad[t] = 0.0
        rec[t] = rec_frame(x[t, :72], x[t, 72:], parents, J_rest, v_shaped, feat, posedirs, w_joint, w_val,
                           anchor, helper, faces, n_faces, v_off, Q_off, p_em[t], R_em[t], valid[t], w_p, w_r,
                           grad[t])
        bp[t] = bp_frame(x[t, 3:72], b_index, b_axes, b_lo, b_hi, w_bp, grad[t, 3:72])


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
        parents = as_array(subset.parents, np.int64)
        if np.any(parents[1:] >= np.arange(1, len(parents))):
            raise ValueError("the kinematic tree must list every joint after its parent")
        K, S = subset.ids.shape[0], inputs.p_em.shape[1]
        posedirs = as_array(subset.posedirs).reshape(-1, 3 * K)  # (207, 3K)
        feat = as_array(np.flatnonzero(np.abs(posedirs).max(axis=1) > 0), np.int64)  # features that move a vertex
        weights = as_array(subset.weights)
        w_joint = np.argsort(-weights, axis=1, kind="stable")[:, :max(int((weights > 0).sum(1).max()), 1)]
        faces_mask = as_array(anchors.faces_mask[:S], np.bool_)
        if np.any(faces_mask[:, 1:] & ~faces_mask[:, :-1]):
            raise ValueError("each anchor's faces must come first in faces_mask")
        self.model = (parents, as_array(subset.J_rest), as_array(subset.v_shaped), feat, as_array(posedirs[feat]),
                       as_array(w_joint, np.int64),
                       as_array(np.take_along_axis(weights, w_joint, 1)), as_array(anchors.anchor_local[:S], np.int64),
                       as_array(anchors.helper_local[:S], np.int64), as_array(anchors.faces_local[:S], np.int64),
                       as_array(faces_mask.sum(1), np.int64), as_array(inputs.v_offset), as_array(inputs.Q_offset))
        self.data = (as_array(inputs.p_em), as_array(inputs.R_em), as_array(inputs.valid, np.bool_))
        self._weights = (lambda_rec * lambda_p, lambda_rec * lambda_r, float(lambda_bp),
                         as_array(BOUND_INDEX, np.int64), as_array(BOUND_AXES), as_array(BOUND_LO),
                         as_array(BOUND_HI))

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 75 or len(x) != len(self.data[0]):
            raise ValueError(f"parameters must be ({len(self.data[0])}, 75), got {x.shape}")
        B = len(x)
        rec, bp, grad = np.empty(B), np.empty(B), np.empty((B, 75))
        use_torch_threads()
        _energy_grad(x, *self.model, *self.data, *self._weights, rec, bp, grad)
        return rec, bp, grad

    def objective(self, x: torch.Tensor) -> torch.Tensor:
        """E_S1 per frame (B,) of x (B, 75) as a torch function, differentiable through autograd."""
        return _TorchObjective.apply(x, self)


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
