"""Posing only some vertices of an SMPL-layout model, per frame, plus its regressed joints.

Vertices: the usual SMPL chain (shape blend, pose blend, LBS) evaluated on a vertex subset — the
same for all frames (K,) or per frame (B, K) — with the subset's blend data gathered once, so a
solver that re-poses the same subset many times pays only for those vertices.

Joints: ``J_regressor`` applied to the posed mesh, computed exactly without posing the regressor's
support. Since a posed vertex is ``Σ_k W_vk (A_k [v̄_v + P_v f] )`` (A: joint transforms, f: pose
feature, P: pose blend shapes), joint j is ``Σ_k A_k [Σ_v R_jv W_vk (v̄_v + P_v f)]`` and the sums
over vertices are precomputed once per model (:class:`JointBlend`).
"""

from __future__ import annotations

import numpy as np
import torch
from smplx.lbs import batch_rigid_transform, batch_rodrigues


class JointBlend:
    """Per-model sums over the regressor's support: C (24, 24), P0 (24, 24, 3), P_beta
    (24, 24, 3, 10) and Q (207, 24·24·3) (see the module docstring)."""

    def __init__(self, smpl: torch.nn.Module) -> None:
        R = smpl.J_regressor
        support = torch.nonzero(R.abs().sum(0) > 0).flatten()
        RW = R[:, support, None] * smpl.lbs_weights[None, support]  # (24, S, 24)
        V = smpl.v_template.shape[0]
        self.C = RW.sum(1)
        self.P0 = torch.einsum("jsk,sc->jkc", RW, smpl.v_template[support])
        self.P_beta = torch.einsum("jsk,scl->jkcl", RW, smpl.shapedirs[support])
        posedirs = smpl.posedirs.view(-1, V, 3)[:, support]  # (207, S, 3)
        self.Q = torch.einsum("jsk,psc->pjkc", RW, posedirs).reshape(posedirs.shape[0], -1)  # (207, 24*24*3)
        self.row_sum = R.sum(1)


class PosedSubset:
    """Pose ``vertex_ids`` ((K,) or (B, K)) of ``smpl`` with fixed ``betas`` (10,)."""

    def __init__(self, smpl: torch.nn.Module, blend: JointBlend, betas: torch.Tensor, vertex_ids) -> None:
        dev = smpl.v_template.device
        ids = torch.as_tensor(np.asarray(vertex_ids), dtype=torch.long, device=dev)
        self.ids = ids if ids.dim() == 2 else ids[None]
        V = smpl.v_template.shape[0]
        v_shaped = smpl.v_template + torch.einsum("l,vcl->vc", betas, smpl.shapedirs)
        self.J_rest = smpl.J_regressor @ v_shaped  # (24, 3)
        self.v_shaped = v_shaped[self.ids]  # (b, K, 3)
        b, K = self.ids.shape
        self.posedirs = smpl.posedirs.view(-1, V, 3)[:, self.ids].permute(1, 0, 2, 3).reshape(b, -1, 3 * K)  # (b, 207, 3K)
        self.weights = smpl.lbs_weights[self.ids]  # (b, K, 24)
        self.parents = smpl.parents
        self.blend = blend
        self.P = blend.P0 + torch.einsum("jkcl,l->jkc", blend.P_beta, betas)

    def __call__(self, poses_root: torch.Tensor, poses_body: torch.Tensor, trans: torch.Tensor,
                 joints: bool = True) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """Vertices (B, K, 3), regressed joints (B, 24, 3) (None unless ``joints``) and global joint
        rotations (B, 24, 3, 3) for axis-angle poses (B, 3)/(B, 69) [rad] and trans (B, 3) [m]."""
        B = poses_root.shape[0]
        rot = batch_rodrigues(torch.cat([poses_root, poses_body], dim=1).reshape(-1, 3)).view(B, 24, 3, 3)
        ident = torch.eye(3, dtype=rot.dtype, device=rot.device)
        pf = (rot[:, 1:] - ident).reshape(B, -1)
        _, A = batch_rigid_transform(rot, self.J_rest.expand(B, -1, -1), self.parents)
        expand = lambda x: x.expand(B, *x.shape[1:])  # noqa: E731
        K = self.ids.shape[1]
        v_posed = expand(self.v_shaped) + torch.bmm(pf[:, None], expand(self.posedirs)).view(B, K, 3)
        T = torch.bmm(expand(self.weights), A[:, :, :3, :].reshape(B, 24, 12)).view(B, K, 3, 4)
        v = (T[..., :3] * v_posed[:, :, None]).sum(-1) + T[..., 3] + trans[:, None]
        J = None
        if joints:
            b = self.blend
            PQ = self.P + (pf @ b.Q).view(B, 24, 24, 3)
            J = (torch.einsum("bkxy,bjky->bjx", A[:, :, :3, :3], PQ) + torch.einsum("jk,bkx->bjx", b.C, A[:, :, :3, 3])
                 + b.row_sum[None, :, None] * trans[:, None])
        return v, J, A[:, :, :3, :3]
