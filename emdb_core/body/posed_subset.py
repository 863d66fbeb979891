"""Posing only some vertices of an SMPL-layout model, plus its joints, for solvers that re-pose
the same vertices many times.

Vertices: the usual SMPL chain (shape blend, pose blend, LBS) on a vertex subset, the same for
all frames (K,) — the pose blend and the skinning are then one matrix product each over all
frames — or one per frame (B, K), with the subset's blend data gathered once.

Joints: as ``smplx`` returns them (``joints[:, :24]``): the rest joints ``J_regressor · v_shaped``
carried through the kinematic chain, plus ``trans``. The chain is walked by tree depth (all
joints of one depth in one product; SMPL's tree is 9 deep) rather than joint by joint as
``smplx.lbs.batch_rigid_transform`` does; the result is the same transform.
"""

from __future__ import annotations

import numpy as np
import torch
from smplx.lbs import batch_rodrigues


class KinematicChain:
    """Global joint rotations and positions of a kinematic tree ``parents`` (J,) (parent index,
    -1 or any value for the root at 0) with rest joints ``J_rest`` (J, 3) [m]."""

    def __init__(self, parents: torch.Tensor, J_rest: torch.Tensor) -> None:
        parents = [int(p) for p in parents]
        depth = [0] * len(parents)
        for j in range(1, len(parents)):
            depth[j] = depth[parents[j]] + 1
        levels = [[j for j in range(len(parents)) if depth[j] == d] for d in range(max(depth) + 1)]
        dev = J_rest.device
        def as_index(x):
            return torch.as_tensor(x, dtype=torch.long, device=dev)

        # Per level after the root's: its joints, and their parents' positions in the level above.
        self.levels = [(as_index(level), as_index([levels[d - 1].index(parents[j]) for j in level]))
                       for d, level in enumerate(levels) if d]
        self.bones = [(J_rest[idx] - J_rest[torch.as_tensor([parents[j] for j in idx.tolist()], device=dev)])[..., None]
                      for idx, _ in self.levels]  # (n, 3, 1) rest offsets from the parent
        self.J_root = J_rest[0]
        self.order = as_index(np.argsort(np.concatenate(levels)))  # level-major -> joint order

    def __call__(self, rot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Global rotations (B, J, 3, 3) and positions (B, J, 3) for local rotations (B, J, 3, 3)."""
        B = rot.shape[0]
        R_levels, p_levels = [rot[:, :1]], [self.J_root.expand(B, 1, 3)]
        for (idx, parent_at), bone in zip(self.levels, self.bones):
            R_parent = R_levels[-1].index_select(1, parent_at)
            R_levels.append(R_parent @ rot.index_select(1, idx))
            p_levels.append((R_parent @ bone)[..., 0] + p_levels[-1].index_select(1, parent_at))
        return (torch.cat(R_levels, 1).index_select(1, self.order),
                torch.cat(p_levels, 1).index_select(1, self.order))


def posedirs_by_vertex(smpl: torch.nn.Module) -> torch.Tensor:
    """SMPL's pose blend shapes (V, 3, 207) vertex-major (each vertex's rows contiguous), made once
    per model and kept on it."""
    cached = getattr(smpl, "_posedirs_by_vertex", None)
    if cached is None or cached.device != smpl.posedirs.device:
        V = smpl.v_template.shape[0]
        cached = smpl.posedirs.T.reshape(V, 3, -1).contiguous()
        smpl._posedirs_by_vertex = cached
    return cached


class PosedSubset:
    """Pose ``vertex_ids`` of ``smpl`` with fixed ``betas`` (10,): one subset (K,) for all frames
    (the pose blend and the skinning are then one matrix product each) or one per frame (B, K)."""

    def __init__(self, smpl: torch.nn.Module, betas: torch.Tensor, vertex_ids) -> None:
        dev = smpl.v_template.device
        self.ids = torch.as_tensor(np.asarray(vertex_ids), dtype=torch.long, device=dev)
        if self.ids.dim() not in (1, 2):
            raise ValueError(f"vertex_ids must be (K,) or (B, K), got shape {tuple(self.ids.shape)}")
        V = smpl.v_template.shape[0]
        v_shaped = smpl.v_template + torch.einsum("l,vcl->vc", betas, smpl.shapedirs)
        self.J_rest = smpl.J_regressor @ v_shaped  # (24, 3)
        self.v_shaped = v_shaped[self.ids]  # (K, 3) or (B, K, 3)
        if self.ids.dim() == 1:
            self.posedirs = smpl.posedirs.view(-1, V, 3)[:, self.ids].reshape(-1, 3 * len(self.ids))  # (207, 3K)
        else:  # (B, 207, 3K), gathered from the vertex-major copy (V, 3, 207)
            self.posedirs = posedirs_by_vertex(smpl)[self.ids].flatten(1, 2).transpose(1, 2)
        self.weights = smpl.lbs_weights[self.ids]  # (K, 24) or (B, K, 24)
        self.parents = smpl.parents  # (24,), the root's is -1
        self.chain = KinematicChain(smpl.parents, self.J_rest)

    def __call__(self, poses_root: torch.Tensor, poses_body: torch.Tensor,
                 trans: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Vertices (B, K, 3), joints (B, 24, 3) and global joint
        rotations (B, 24, 3, 3) for axis-angle poses (B, 3)/(B, 69) [rad] and trans (B, 3) [m]."""
        B, K = poses_root.shape[0], self.ids.shape[-1]
        rot = batch_rodrigues(torch.cat([poses_root, poses_body], dim=1).reshape(-1, 3)).view(B, 24, 3, 3)
        ident = torch.eye(3, dtype=rot.dtype, device=rot.device)
        R_global, J_posed = self.chain(rot)
        # LBS transforms: x -> R x + (J_posed - R J_rest), as (B, 24, 12) rows [R | t].
        t = J_posed - (R_global @ self.J_rest[..., None])[..., 0]
        A = torch.cat([R_global, t[..., None]], dim=-1).reshape(B, 24, 12)
        pose_feature = (rot[:, 1:] - ident).reshape(B, -1)  # (B, 207)
        if self.ids.dim() == 1:
            blend = pose_feature @ self.posedirs
        else:
            blend = torch.bmm(pose_feature[:, None], self.posedirs)
        v_posed = self.v_shaped + blend.view(B, K, 3)
        T = torch.matmul(self.weights, A).view(B, K, 3, 4)
        v = (T[..., :3] * v_posed[:, :, None]).sum(-1) + T[..., 3] + trans[:, None]
        return v, J_posed + trans[:, None], R_global
