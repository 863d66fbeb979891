"""Posing only some vertices of an SMPL-layout model, per frame, plus its joints.

Vertices: the usual SMPL chain (shape blend, pose blend, LBS) evaluated on a vertex subset — the
same for all frames (K,) or per frame (B, K) — with the subset's blend data gathered once, so a
solver that re-poses the same subset many times pays only for those vertices.

Joints: as ``smplx`` returns them (``joints[:, :24]``): the rest joints ``J_regressor · v_shaped``
carried through the kinematic chain, plus ``trans``. They come with the chain for free.
"""

from __future__ import annotations

import numpy as np
import torch
from smplx.lbs import batch_rigid_transform, batch_rodrigues


class PosedSubset:
    """Pose ``vertex_ids`` ((K,) or (B, K)) of ``smpl`` with fixed ``betas`` (10,)."""

    def __init__(self, smpl: torch.nn.Module, betas: torch.Tensor, vertex_ids) -> None:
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

    def __call__(self, poses_root: torch.Tensor, poses_body: torch.Tensor,
                 trans: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Vertices (B, K, 3), joints (B, 24, 3) and global joint
        rotations (B, 24, 3, 3) for axis-angle poses (B, 3)/(B, 69) [rad] and trans (B, 3) [m]."""
        B = poses_root.shape[0]
        rot = batch_rodrigues(torch.cat([poses_root, poses_body], dim=1).reshape(-1, 3)).view(B, 24, 3, 3)
        ident = torch.eye(3, dtype=rot.dtype, device=rot.device)
        pf = (rot[:, 1:] - ident).reshape(B, -1)
        J_posed, A = batch_rigid_transform(rot, self.J_rest.expand(B, -1, -1), self.parents)
        expand = lambda x: x.expand(B, *x.shape[1:])  # noqa: E731
        K = self.ids.shape[1]
        v_posed = expand(self.v_shaped) + torch.bmm(pf[:, None], expand(self.posedirs)).view(B, K, 3)
        T = torch.bmm(expand(self.weights), A[:, :, :3, :].reshape(B, 24, 12)).view(B, K, 3, 4)
        v = (T[..., :3] * v_posed[:, :, None]).sum(-1) + T[..., 3] + trans[:, None]
        return v, J_posed + trans[:, None], A[:, :, :3, :3]
