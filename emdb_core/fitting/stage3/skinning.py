"""The SMPL deformation of stage 3: canonical space is the subject's shaped rest pose (T-pose,
SMPL's body frame); a pose Ω = (θ_r, θ_b, t) maps a canonical point x_c to the world by linear
blend skinning, x_w = Σ_j w_j A_j(θ) x_c + t. A world sample goes back by inverse LBS with the
skinning weights of its nearest posed body vertices: x_c = (Σ_j w_j A_j)^{-1} (x_w - t).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from emdb_core.body.model import BodyModel


class Skinning(torch.nn.Module):
    """LBS of one subject (``betas`` (10,)) with ``knn`` nearest vertices for the inverse; the
    nearest-vertex search uses every ``vertex_stride``-th vertex."""

    def __init__(self, model: BodyModel, betas: np.ndarray, knn: int = 4, vertex_stride: int = 4) -> None:
        super().__init__()
        self.model = model
        self.knn = knn
        self.register_buffer("betas", torch.as_tensor(betas, dtype=torch.float32)[None])
        self.register_buffer("rest", torch.as_tensor(model.rest_vertices(betas), dtype=torch.float32))
        self.register_buffer("weights", model.smpl.lbs_weights.detach().float())
        self.register_buffer("ids", torch.arange(0, model.num_vertices, vertex_stride))

    def transforms(self, poses_root: torch.Tensor, poses_body: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
        """Per-joint canonical-to-world transforms (B, 24, 4, 4) of poses (B, 3), (B, 69), (B, 3)."""
        A = self.model._rigid(poses_root, poses_body, self.betas)[1]
        return A + _translation(trans)[:, None]

    def posed(self, A: torch.Tensor, vertex_ids: torch.Tensor) -> torch.Tensor:
        """Posed body vertices ``vertex_ids`` (B, K, 3) in the world, without SMPL's pose blend
        shapes."""
        M = torch.einsum("vj,bjrc->bvrc", self.weights[vertex_ids], A)
        return torch.einsum("bvrc,vc->bvr", M[..., :3, :3], self.rest[vertex_ids]) + M[..., :3, 3]

    def frame(self, A: torch.Tensor) -> "PosedFrame":
        """One frame posed by transforms A (1, 24, 4, 4), ready for inverse LBS."""
        return PosedFrame(self, A)


class PosedFrame:
    """A frame's transforms and the nearest-vertex search over its posed (subsampled) vertices."""

    def __init__(self, skin: Skinning, A: torch.Tensor) -> None:
        self.skin, self.A = skin, A
        self.anchors = skin.posed(A.detach(), skin.ids)[0]
        self.tree = cKDTree(self.anchors.cpu().numpy()) if self.anchors.device.type == "cpu" else None

    def nearest(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Indices (N, k) of the k nearest anchors to ``points`` (N, 3) and their distances (N, k)."""
        k = self.skin.knn
        if self.tree is not None:
            dist, idx = self.tree.query(points.detach().numpy(), k)
            return torch.as_tensor(idx), torch.as_tensor(dist, dtype=points.dtype)
        found = [torch.cdist(points[s:s + 16384].detach(), self.anchors).topk(k, dim=-1, largest=False)
                 for s in range(0, len(points), 16384)]
        return torch.cat([f.indices for f in found]), torch.cat([f.values for f in found])

    def to_canonical(self, x_world: torch.Tensor) -> torch.Tensor:
        """Canonical points (N, 3) of world points (N, 3); differentiable in A and x."""
        idx, dist = self.nearest(x_world)
        inv = 1.0 / (dist + 1e-4)
        w = torch.einsum("nk,nkj->nj", inv / inv.sum(-1, keepdim=True), self.skin.weights[self.skin.ids][idx])
        M = torch.einsum("nj,jrc->nrc", w, self.A[0])
        return torch.einsum("nrc,nc->nr", _inverse3(M[:, :3, :3]), x_world - M[:, :3, 3])


def _inverse3(M: torch.Tensor) -> torch.Tensor:
    """Inverses (N, 3, 3) of invertible 3×3 matrices (N, 3, 3) by the adjugate."""
    a, b, c = M[:, 0], M[:, 1], M[:, 2]
    adj = torch.stack([torch.cross(b, c, dim=-1), torch.cross(c, a, dim=-1), torch.cross(a, b, dim=-1)], -1)
    return adj / (a * adj[:, :, 0]).sum(-1)[:, None, None]


def _translation(trans: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) matrices that are zero except for the translation column."""
    out = torch.zeros(trans.shape[0], 4, 4, dtype=trans.dtype, device=trans.device)
    out[:, :3, 3] = trans
    return out
