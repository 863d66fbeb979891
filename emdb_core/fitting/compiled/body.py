"""The SMPL chain and its reverse pass for one frame, as compiled (numba) building blocks of the
CPU energy kernels (:mod:`.sensor` for E_S1, :mod:`.world` for E_S2).

Forward (:func:`pose_vertices`): axis-angle (3J,) [rad] -> Rodrigues -> kinematic chain (global
rotations and posed joints, without the translation) -> the LBS transform of each joint -> per
vertex, its pose-blended rest vertex and blended transform. The reverse (:func:`unpose_vertices`)
takes the gradients with respect to the posed vertices and joints and adds the gradient with
respect to the axis-angles and the translation. Every array is float64 and every function works on
one frame, so kernels run frames in parallel. :func:`blend_record` prepares a body's
:class:`~.records.Blend` once, for both kernels.
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from numba import njit

from emdb_core.body.posed_subset import PosedSubset
from emdb_core.fitting.compiled.records import Blend, Chain, build


@njit(cache=True, inline="always")
def cross(a, b, out) -> None:
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True, inline="always")
def dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, inline="always")
def matmul(A, B, out, transpose_a: bool = False, transpose_b: bool = False) -> None:
    """out (3, 3) = op(A) op(B), op the transpose where asked."""
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += (A[k, i] if transpose_a else A[i, k]) * (B[j, k] if transpose_b else B[k, j])
            out[i, j] = acc


@njit(cache=True, inline="always")
def matvec(A, v, out, transpose: bool = False) -> None:
    """out (3,) = op(A) v."""
    for i in range(3):
        out[i] = (A[0, i] * v[0] + A[1, i] * v[1] + A[2, i] * v[2]) if transpose else (
            A[i, 0] * v[0] + A[i, 1] * v[1] + A[i, 2] * v[2])


@njit(cache=True, inline="always")
def add_outer(out, a, b, scale: float) -> None:
    """out (3, 3) += scale a b^T."""
    for i in range(3):
        for j in range(3):
            out[i, j] += scale * a[i] * b[j]


@njit(cache=True)
def rodrigues(v, R) -> None:
    """R (3, 3) of the axis-angle ``v`` (3,)."""
    th2 = dot(v, v)
    if th2 < 1e-16:
        a, b = 1.0, 0.5
    else:
        th = np.sqrt(th2)
        a, b = np.sin(th) / th, (1.0 - np.cos(th)) / th2
    x, y, z = v[0], v[1], v[2]  # R = I + a [v]x + b [v]x^2, [v]x^2 = v v^T - |v|^2 I
    R[0, 0], R[0, 1], R[0, 2] = 1.0 + b * (x * x - th2), b * x * y - a * z, b * x * z + a * y
    R[1, 0], R[1, 1], R[1, 2] = b * x * y + a * z, 1.0 + b * (y * y - th2), b * y * z - a * x
    R[2, 0], R[2, 1], R[2, 2] = b * x * z - a * y, b * y * z + a * x, 1.0 + b * (z * z - th2)


@njit(cache=True)
def rodrigues_grad(v, R, G, out) -> None:
    """out (3,) += d<G, R(v)>/dv for R = R(v) (3, 3) and a gradient G (3, 3) with respect to R.

    With dR/dv_k = (v_k [v]x + [v x (I - R) e_k]x) R / |v|^2 (Gallego & Yezzi 2015) and
    <H, [a]x> = a . w for H = G R^T and w its axial vector (H21 - H12, H02 - H20, H10 - H01):
    d/dv = (v (v . w) + (I - R)^T (w x v)) / |v|^2, which tends to w as v -> 0."""
    w0 = w1 = w2 = 0.0
    for m in range(3):  # H_ij = sum_m G_im R_jm
        w0 += G[2, m] * R[1, m] - G[1, m] * R[2, m]
        w1 += G[0, m] * R[2, m] - G[2, m] * R[0, m]
        w2 += G[1, m] * R[0, m] - G[0, m] * R[1, m]
    th2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    if th2 < 1e-16:
        out[0] += w0
        out[1] += w1
        out[2] += w2
        return
    vw = v[0] * w0 + v[1] * w1 + v[2] * w2
    c = (w1 * v[2] - w2 * v[1], w2 * v[0] - w0 * v[2], w0 * v[1] - w1 * v[0])  # w x v
    for k in range(3):
        out[k] += (v[k] * vw + c[k] - (R[0, k] * c[0] + R[1, k] * c[1] + R[2, k] * c[2])) / th2


@njit(cache=True)
def chain_forward(pose, parents, J_rest, Rl, Rg, Jp, At) -> None:
    """For the axis-angles ``pose`` (3J,) of a tree ``parents`` (J,) (each joint after its parent)
    with rest joints ``J_rest`` (J, 3): local and global rotations Rl, Rg (J, 3, 3), posed joints
    Jp (J, 3) and LBS translations At = Jp - Rg J_rest (J, 3), without the body's translation."""
    u = np.empty(3)
    for j in range(J_rest.shape[0]):
        rodrigues(pose[3 * j:3 * j + 3], Rl[j])
    Rg[0] = Rl[0]
    Jp[0] = J_rest[0]
    for j in range(1, J_rest.shape[0]):
        p = parents[j]
        matmul(Rg[p], Rl[j], Rg[j])
        for c in range(3):
            u[c] = J_rest[j, c] - J_rest[p, c]
        matvec(Rg[p], u, Jp[j])
        for c in range(3):
            Jp[j, c] += Jp[p, c]
    for j in range(J_rest.shape[0]):
        matvec(Rg[j], J_rest[j], u)
        for c in range(3):
            At[j, c] = Jp[j, c] - u[c]


@njit(cache=True)
def pose_features(Rl, feat, out) -> None:
    """The pose blend features out (F,) = (R_local[j] - I) entries ``feat`` (F,) of the 9 (J - 1)
    body-joint features (the root's rotation is not one)."""
    for i in range(feat.shape[0]):
        f = feat[i]
        a, b = (f % 9) // 3, f % 3
        out[i] = Rl[1 + f // 9, a, b] - (1.0 if a == b else 0.0)


@njit(cache=True, inline="always")
def skin(vp, joints, weights, Rg, At, trans, M, v) -> None:
    """LBS of one pose-blended rest vertex vp (3,) with ``weights`` (W,) on ``joints`` (W,):
    its blended rotation part M (3, 3) and the posed vertex v (3,) = M vp + sum_j w_j At_j + trans."""
    M[:] = 0.0
    for c in range(3):
        v[c] = trans[c]
    for m in range(joints.shape[0]):
        j, wt = joints[m], weights[m]
        for a in range(3):
            v[a] += wt * At[j, a]
            for b in range(3):
                M[a, b] += wt * Rg[j, a, b]
    for a in range(3):
        v[a] += M[a, 0] * vp[0] + M[a, 1] * vp[1] + M[a, 2] * vp[2]


@njit(cache=True, inline="always")
def skin_backward(gv, vp, M, joints, weights, gRg, gAt, gvp) -> None:
    """Reverse of :func:`skin` for the gradient gv (3,) of its vertex: adds to gRg (J, 3, 3) and
    gAt (J, 3) and writes the gradient gvp (3,) of the pose-blended rest vertex."""
    for m in range(joints.shape[0]):
        j, wt = joints[m], weights[m]
        for a in range(3):
            gAt[j, a] += wt * gv[a]
            for b in range(3):
                gRg[j, a, b] += wt * gv[a] * vp[b]
    matvec(M, gv, gvp, True)


@njit(cache=True)
def chain_backward(pose, parents, J_rest, Rl, Rg, gRg, gAt, gJp, gRl, out) -> None:
    """Reverse of :func:`chain_forward`: from the gradients with respect to Rg (J, 3, 3), At and
    Jp (J, 3) (all three are used up as scratch) and the pose blend's gradient already in gRl
    (J, 3, 3), adds the gradient with respect to ``pose`` to out (3J,)."""
    S1, S2, u = np.empty((3, 3)), np.empty((3, 3)), np.empty(3)
    J = J_rest.shape[0]
    for j in range(J):  # At = Jp - Rg J_rest
        add_outer(gRg[j], gAt[j], J_rest[j], -1.0)
        for c in range(3):
            gJp[j, c] += gAt[j, c]
    for j in range(J - 1, 0, -1):
        p = parents[j]
        matmul(Rg[p], gRg[j], S1, True)
        matmul(gRg[j], Rl[j], S2, False, True)
        for c in range(3):
            u[c] = J_rest[j, c] - J_rest[p, c]
        for a in range(3):
            gJp[p, a] += gJp[j, a]
            for b in range(3):
                gRl[j, a, b] += S1[a, b]
                gRg[p, a, b] += S2[a, b] + gJp[j, a] * u[b]
    gRl[0] += gRg[0]
    for j in range(J):
        rodrigues_grad(pose[3 * j:3 * j + 3], Rl[j], gRl[j], out[3 * j:3 * j + 3])


def use_torch_threads() -> None:
    """Run the kernels' parallel loops on as many threads as torch is given."""
    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))


@njit(cache=True)
def pose_vertices(pose, trans, chain, blend, ids):
    """Pose the vertices ``ids`` (K,) of ``blend`` at the axis-angles ``pose`` (3J,) [rad] and
    translation ``trans`` (3,) [m]. Returns the posed vertices v (K, 3) and what the reverse pass
    needs: local and global rotations Rl, Rg (J, 3, 3), posed joints Jp (J, 3) (without
    ``trans``), pose-blended rest vertices vp (K, 3) and blended rotations M (K, 3, 3)."""
    J, K, F = chain.J_rest.shape[0], ids.shape[0], blend.feat.shape[0]
    Rl, Rg = np.empty((J, 3, 3)), np.empty((J, 3, 3))
    Jp, At = np.empty((J, 3)), np.empty((J, 3))
    chain_forward(pose, chain.parents, chain.J_rest, Rl, Rg, Jp, At)
    pf = np.empty(F)
    pose_features(Rl, blend.feat, pf)
    vp, M, v = np.empty((K, 3)), np.empty((K, 3, 3)), np.empty((K, 3))
    for k in range(K):
        vid = ids[k]
        for c in range(3):
            acc = blend.v_shaped[vid, c]
            pd = blend.posedirs[vid, c]
            for i in range(F):
                acc += pf[i] * pd[i]
            vp[k, c] = acc
        skin(vp[k], blend.w_joint[vid], blend.w_val[vid], Rg, At, trans, M[k], v[k])
    return v, Rl, Rg, Jp, vp, M


@njit(cache=True)
def unpose_vertices(pose, chain, blend, ids, Rl, Rg, vp, M, gv, gJp, grad) -> None:
    """Reverse of :func:`pose_vertices`: from the gradients with respect to the posed vertices gv
    (K, 3) and the posed joints gJp (J, 3) (used up as scratch), adds the gradient with respect to
    [pose | trans] to grad (3J + 3,)."""
    J, F = chain.J_rest.shape[0], blend.feat.shape[0]
    gRg, gRl = np.zeros((J, 3, 3)), np.zeros((J, 3, 3))
    gAt, gvp, gpf = np.zeros((J, 3)), np.empty(3), np.zeros(F)
    for k in range(ids.shape[0]):
        vid = ids[k]
        skin_backward(gv[k], vp[k], M[k], blend.w_joint[vid], blend.w_val[vid], gRg, gAt, gvp)
        pd = blend.posedirs[vid]
        for i in range(F):  # the pose features' gradient, one contiguous pass per vertex
            gpf[i] += pd[0, i] * gvp[0] + pd[1, i] * gvp[1] + pd[2, i] * gvp[2]
        for c in range(3):
            grad[3 * J + c] += gv[k, c]
    for i in range(F):
        f = blend.feat[i]
        gRl[1 + f // 9, (f % 9) // 3, f % 3] += gpf[i]
    for j in range(J):  # the joints move with the translation as the vertices do
        for c in range(3):
            grad[3 * J + c] += gJp[j, c]
    chain_backward(pose, chain.parents, chain.J_rest, Rl, Rg, gRg, gAt, gJp, gRl, grad)


def chain_record(subset: PosedSubset) -> Chain:
    """The kinematic tree of ``subset`` as the kernels take it."""
    parents = subset.parents.detach().cpu().numpy().astype(np.int64)
    if np.any(parents[1:] >= np.arange(1, len(parents))):
        raise ValueError("the kinematic tree must list every joint after its parent")
    return build(Chain, parents=parents, J_rest=subset.J_rest)


def blend_record(subset: PosedSubset) -> Blend:
    """The blend data of ``subset``'s vertices (one subset for all frames), vertex-major, with
    only the pose features that move one of them and each vertex's nonzero weights."""
    if subset.ids.dim() != 1:
        raise ValueError("the compiled kernels need one vertex subset for all frames")
    K = subset.ids.shape[0]
    posedirs = subset.posedirs.detach().cpu().numpy().reshape(-1, K, 3)  # (207, K, 3)
    feat = np.flatnonzero(np.abs(posedirs).max(axis=(1, 2)) > 0)  # features that move a vertex
    weights = subset.weights.detach().cpu().numpy()
    w_joint = np.argsort(-weights, axis=1, kind="stable")[:, :max(int((weights > 0).sum(1).max()), 1)]
    return build(Blend, v_shaped=subset.v_shaped, feat=feat, posedirs=posedirs[feat].transpose(1, 2, 0),
                 w_joint=w_joint, w_val=np.take_along_axis(weights, w_joint, 1))
