"""E_S1 and its gradient in one compiled pass per frame (numba), for stage 1 on the CPU.

The same objective as :class:`~emdb_core.fitting.stage1.TorchSensorEnergy` builds from torch
operations (axis-angle -> Rodrigues -> kinematic chain -> pose blend shapes -> LBS of the sensor
vertices -> anchor frames -> calibrated offsets -> E_rec, plus E_bp), with the reverse pass
written out by hand and both in float64. Torch's version costs about 300 small tensor operations
per evaluation, so at stage 1's sizes it is bound by their overhead; here one frame's forward and
backward is one loop body, and frames run in parallel (``numba.prange``) on the threads torch is
given. ``tests/unit/test_fitting_terms.py`` holds it equal to the torch version, value and gradient.

Parameters x (B, 75) = [root axis-angle (3) | body (69) [rad] | trans (3) [m]], EM-local frame.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange, types

from emdb_core.body.posed_subset import PosedSubset
from emdb_core.fitting.compiled.body import (
    blend_record,
    chain_record,
    cross,
    dot,
    matmul,
    matvec,
    pose_vertices,
    rodrigues,
    rodrigues_grad,
    unpose_vertices,
    use_torch_threads,
)
from emdb_core.fitting.compiled.records import (
    Blend,
    Chain,
    Measurements,
    PoseBounds,
    RecWeights,
    SensorModel,
    Stage1Out,
    build,
    numba_type,
)
from emdb_core.fitting.evaluator import N_PARAMS
from emdb_core.fitting.inputs import SequenceInputs
from emdb_core.fitting.terms import BOUND_AXES, BOUND_HI, BOUND_INDEX, BOUND_LO
from emdb_core.sensors.virtual import AnchorSet

ASIN_EDGE = 1e-7  # asin's argument stays this far inside ±1, where its derivative is finite (gimbal lock)


@njit(cache=True, inline="always")
def _normal_sum(v, faces, n_faces, n, e1, e2, fn) -> None:
    """n (3,) = the sum of the (area-weighted) normals of the first ``n_faces`` ``faces`` (F, 3) of
    the posed vertices v (K, 3); e1, e2, fn: (3,) scratch."""
    n[:] = 0.0
    for f in range(n_faces):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        for c in range(3):
            e1[c] = v[i1, c] - v[i0, c]
            e2[c] = v[i2, c] - v[i0, c]
        cross(e1, e2, fn)
        for c in range(3):
            n[c] += fn[c]


@njit(cache=True, inline="always")
def anchor_frame(v, s, sm, R_a, frame, work):
    """The anchor frame R_a (3, 3) of sensor s on the posed vertices v (K, 3): columns x (the
    direction to the helper vertex, made tangent), y = z × x, z (the unit normal of its faces).
    Keeps z, h (anchor to helper) and x in the rows of ``frame`` (3, 3) for the reverse pass and
    returns |n|, |x before normalising| and h·z. ``work`` (3, 3): scratch."""
    z, h, x = frame[0], frame[1], frame[2]
    n, e1, e2 = work[0], work[1], work[2]
    ia, ih = sm.anchor[s], sm.helper[s]
    _normal_sum(v, sm.faces[s], sm.n_faces[s], n, e1, e2, z)
    nn = np.sqrt(dot(n, n))
    for c in range(3):
        z[c] = n[c] / nn
        h[c] = v[ih, c] - v[ia, c]
    hz = dot(h, z)
    for c in range(3):
        x[c] = h[c] - hz * z[c]
    xn = np.sqrt(dot(x, x))
    for c in range(3):
        x[c] /= xn
    cross(z, x, e1)
    for c in range(3):
        R_a[c, 0], R_a[c, 1], R_a[c, 2] = x[c], e1[c], z[c]
    return nn, xn, hz


@njit(cache=True, inline="always")
def sensor_residual(R_a, p_a, v_off, Q_off, p_em, R_em, w, G, gp) -> float:
    """E_rec's term of one sensor whose anchor frame is R_a (3, 3) at p_a (3,) [m], with the
    offsets v_off (3,), Q_off (3, 3) and the measurement p_em (3,), R_em (3, 3):
    w_p |R_a v_off + p_a - p_em|² + w_r |R_a Q_off - R_em|²_F. Writes its gradient with respect
    to R_a to G (3, 3) and with respect to p_a to gp (3,)."""
    dR = np.empty((3, 3))
    matvec(R_a, v_off, gp)
    matmul(R_a, Q_off, dR)
    for a in range(3):
        gp[a] += p_a[a] - p_em[a]  # the position residual, for now
        for b in range(3):
            dR[a, b] -= R_em[a, b]
    e = w.w_p * dot(gp, gp) + w.w_r * np.sum(dR * dR)
    matmul(dR, Q_off, G, False, True)  # dE/dR_a = 2 w_r (R_v - R_em) Q^T + 2 w_p dp v_off^T
    for a in range(3):
        for b in range(3):
            G[a, b] = 2.0 * w.w_r * G[a, b] + 2.0 * w.w_p * gp[a] * v_off[b]
    for a in range(3):
        gp[a] *= 2.0 * w.w_p
    return e


@njit(cache=True, inline="always")
def anchor_frame_backward(v, s, sm, frame, nn, xn, hz, G, gv, work) -> None:
    """Reverse of :func:`anchor_frame`: adds the gradient of the posed vertices for the gradient
    G (3, 3) with respect to R_a (used up) to gv (K, 3). ``work`` (6, 3): scratch."""
    z, h, x = frame[0], frame[1], frame[2]
    gx, gy, gz, gh, e1, e2 = work[0], work[1], work[2], work[3], work[4], work[5]
    for c in range(3):
        gx[c], gy[c], gz[c] = G[c, 0], G[c, 1], G[c, 2]
    cross(x, gy, e1)  # y = z × x
    cross(gy, z, e2)
    for c in range(3):
        gz[c] += e1[c]
        gx[c] += e2[c]
    gxx = dot(gx, x)
    for c in range(3):  # x = x' / |x'|, then x' = h - (h·z) z
        gx[c] = (gx[c] - gxx * x[c]) / xn
    gxz = dot(gx, z)
    for c in range(3):
        gh[c] = gx[c] - gxz * z[c]
        gz[c] += -gxz * h[c] - hz * gx[c]
    gzz = dot(gz, z)
    for c in range(3):  # z = n / |n|; gz now holds the gradient of n
        gz[c] = (gz[c] - gzz * z[c]) / nn
    faces, ia, ih = sm.faces[s], sm.anchor[s], sm.helper[s]
    for f in range(sm.n_faces[s]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        for c in range(3):
            e1[c] = v[i2, c] - v[i0, c]
            e2[c] = v[i1, c] - v[i0, c]
        cross(e1, gz, gx)  # d/d(v1 - v0) of (v1 - v0) × (v2 - v0)
        cross(gz, e2, gy)  # d/d(v2 - v0)
        for c in range(3):
            gv[i1, c] += gx[c]
            gv[i2, c] += gy[c]
            gv[i0, c] -= gx[c] + gy[c]
    for c in range(3):
        gv[ih, c] += gh[c]
        gv[ia, c] -= gh[c]


@njit(cache=True)
def rec_frame(pose, trans, chain, blend, sm, p_em, R_em, valid, w, grad) -> float:
    """E_rec (weights ``w``) of one frame at the axis-angles ``pose`` (3J,) [rad] and ``trans``
    (3,) [m], from its measurements p_em (S, 3), R_em (S, 3, 3) and valid (S,); adds its gradient
    to grad (3J + 3,) = [pose | trans]."""
    v, Rl, Rg, Jp, vp, M = pose_vertices(pose, trans, chain, blend, sm.ids)
    gv = np.zeros(v.shape)
    R_a, G, frame = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    gp, work = np.empty(3), np.empty((6, 3))
    e = 0.0
    for s in range(sm.anchor.shape[0]):
        if not valid[s]:
            continue
        ia = sm.anchor[s]
        nn, xn, hz = anchor_frame(v, s, sm, R_a, frame, work)
        e += sensor_residual(R_a, v[ia], sm.v_off[s], sm.Q_off[s], p_em[s], R_em[s], w, G, gp)
        for c in range(3):
            gv[ia, c] += gp[c]
        anchor_frame_backward(v, s, sm, frame, nn, xn, hz, G, gv, work)
    unpose_vertices(pose, chain, blend, sm.ids, Rl, Rg, vp, M, gv, np.zeros(Jp.shape), grad)
    return e


@njit(cache=True, inline="always")
def _excess(angle, lo, hi) -> float:
    return min(angle - lo, 0.0) + max(angle - hi, 0.0)


@njit(cache=True)
def bp_frame(pose, bounds, grad) -> float:
    """E_bp (weight ``bounds.w_bp``) of one frame's body pose (69,) [rad]: the squared excess of
    each bounded joint's anatomical angles (:func:`emdb_core.fitting.terms.anatomical_angles`) over
    its range (:class:`~.records.PoseBounds`); adds its gradient to grad (69,). With M = Aᵀ R A the
    angles are atan2(M21, M11), asin(-M01), atan2(M02, M00), and the gradient reaches R as
    A (dE/dM) Aᵀ."""
    work = np.empty((6, 3, 3))
    R, AR, M, GM, AG, G = work[0], work[1], work[2], work[3], work[4], work[5]
    e = 0.0
    index, lo, hi = bounds.index, bounds.lo, bounds.hi
    for i in range(index.shape[0]):
        v = pose[index[i]:index[i] + 3]
        A = bounds.axes[i]
        rodrigues(v, R)
        matmul(A, R, AR, transpose_a=True)
        matmul(AR, A, M)
        r0, r2 = M[1, 1] ** 2 + M[2, 1] ** 2, M[0, 0] ** 2 + M[0, 2] ** 2
        s = min(max(-M[0, 1], -1.0 + ASIN_EDGE), 1.0 - ASIN_EDGE)
        d0 = _excess(np.arctan2(M[2, 1], M[1, 1]), lo[i, 0], hi[i, 0])
        d1 = _excess(np.arcsin(s), lo[i, 1], hi[i, 1])
        d2 = _excess(np.arctan2(M[0, 2], M[0, 0]), lo[i, 2], hi[i, 2])
        if d0 == 0.0 and d1 == 0.0 and d2 == 0.0:
            continue
        e += d0 * d0 + d1 * d1 + d2 * d2
        GM[:] = 0.0
        GM[2, 1], GM[1, 1] = 2.0 * d0 * M[1, 1] / r0, -2.0 * d0 * M[2, 1] / r0
        GM[0, 1] = -2.0 * d1 / np.sqrt(1.0 - s * s) if abs(M[0, 1]) < 1.0 - ASIN_EDGE else 0.0
        GM[0, 2], GM[0, 0] = 2.0 * d2 * M[0, 0] / r2, -2.0 * d2 * M[0, 2] / r2
        matmul(A, GM, AG)
        matmul(AG, A, G, transpose_b=True)
        G *= bounds.w_bp
        rodrigues_grad(v, R, G, grad[index[i]:index[i] + 3])
    return bounds.w_bp * e


_SIGNATURE = types.void(types.float64[:, ::1], *map(numba_type, (Chain, Blend, SensorModel, Measurements,
                                                                RecWeights, PoseBounds, Stage1Out)))


@njit(_SIGNATURE, cache=True, parallel=True, fastmath=True)
def _energy_grad(x, chain, blend, sm, data, w, bounds, out):
    """Fill ``out`` for the parameters x (B, 75) of the frames of ``data``; see the module."""
    rec, bp, grad = out.rec, out.bp, out.grad  # numba's parallel loop loses writes through a record's field
    for t in prange(x.shape[0]):
        grad[t] = 0.0
        rec[t] = rec_frame(x[t, :72], x[t, 72:], chain, blend, sm, data.p_em[t], data.R_em[t], data.valid[t], w,
                           grad[t])
        bp[t] = bp_frame(x[t, 3:72], bounds, grad[t, 3:72])


def sensor_model(subset: PosedSubset, anchors: AnchorSet, inputs: SequenceInputs) -> SensorModel:
    """The first S anchors of ``anchors`` as the sensors of ``inputs`` on ``subset`` (which poses
    ``anchors.vertex_ids``), with the calibrated offsets of ``inputs``."""
    S = inputs.p_em.shape[1]
    faces_mask = anchors.faces_mask[:S].cpu().numpy()
    if np.any(faces_mask[:, 1:] & ~faces_mask[:, :-1]):
        raise ValueError("each anchor's faces must come first in faces_mask")
    return build(SensorModel, ids=np.arange(subset.ids.shape[0]), anchor=anchors.anchor_local[:S],
                 helper=anchors.helper_local[:S], faces=anchors.faces_local[:S], n_faces=faces_mask.sum(1),
                 v_off=inputs.v_offset, Q_off=inputs.Q_offset)


class CompiledSensorEnergy:
    """E_S1 = λ_rec E_rec + λ_bp E_bp of one sequence's frames (the :class:`~emdb_core.fitting.
    evaluator.DifferentiableEnergy` interface, float64 numpy).

    ``subset`` poses ``anchors.vertex_ids`` (one subset for all frames) for the subject's β; the
    first S anchors are the sensors of ``inputs`` (its ``p_em`` (T, S, 3) [m], ``R_em``
    (T, S, 3, 3), ``valid`` (T, S) and skin-to-sensor offsets ``v_offset`` (S, 3) [m],
    ``Q_offset`` (S, 3, 3)); x always holds all T frames."""

    def __init__(self, subset: PosedSubset, anchors: AnchorSet, inputs: SequenceInputs, lambda_p: float,
                 lambda_r: float, lambda_rec: float, lambda_bp: float) -> None:
        self.chain, self.blend = chain_record(subset), blend_record(subset)
        self.sensors = sensor_model(subset, anchors, inputs)
        self.data = build(Measurements, p_em=inputs.p_em, R_em=inputs.R_em, valid=inputs.valid)
        self.weights = build(RecWeights, w_p=lambda_rec * lambda_p, w_r=lambda_rec * lambda_r)
        self.bounds = build(PoseBounds, index=BOUND_INDEX, axes=BOUND_AXES, lo=BOUND_LO, hi=BOUND_HI, w_bp=lambda_bp)

    def terms(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The weighted terms λ_rec E_rec and λ_bp E_bp (T,) and the gradient of their sum (T, 75)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        T = len(self.data.p_em)
        if x.shape != (T, N_PARAMS):
            raise ValueError(f"parameters must be ({T}, {N_PARAMS}), got {x.shape}")
        out = Stage1Out(np.empty(T), np.empty(T), np.empty((T, N_PARAMS)))
        use_torch_threads()
        _energy_grad(x, self.chain, self.blend, self.sensors, self.data, self.weights, self.bounds, out)
        return out.rec, out.bp, out.grad

    def start(self, x: np.ndarray) -> np.ndarray:
        return np.array(x, dtype=np.float64)

    def value_and_grad(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rec, bp, grad = self.terms(x)
        return rec + bp, grad

    def objective(self, x: torch.Tensor) -> torch.Tensor:
        return _TorchObjective.apply(x, self)


class _TorchObjective(torch.autograd.Function):
    """E_S1 (B,) as a torch function of x (B, 75) whose backward is the kernel's own gradient."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, energy: CompiledSensorEnergy) -> torch.Tensor:
        f, grad = energy.value_and_grad(x.detach().cpu().numpy())
        ctx.save_for_backward(torch.as_tensor(grad, dtype=x.dtype, device=x.device))
        return torch.as_tensor(f, dtype=x.dtype, device=x.device)

    @staticmethod
    def backward(ctx, grad_f: torch.Tensor):
        (grad,) = ctx.saved_tensors
        return grad_f[:, None] * grad, None
