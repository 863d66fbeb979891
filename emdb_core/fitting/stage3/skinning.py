"""The SMPL deformation of stage 3: canonical space is the subject's shaped rest pose (T-pose,
SMPL's body frame); a pose Ω = (θ_r, θ_b, t) maps a canonical point x_c to the world by linear
blend skinning, x_w = Σ_j w_j A_j(θ) x_c + t. A world sample goes back by inverse LBS with the
skinning weights of its nearest posed body vertices: x_c = (Σ_j w_j A_j)^{-1} (x_w - t).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.cluster.vq import kmeans2
from scipy.spatial import cKDTree

from emdb_core.body.model import BodyModel


class Skinning(torch.nn.Module):
    """LBS of one subject (``betas`` (10,)) with ``knn`` nearest vertices for the inverse; the
    nearest-vertex search uses every ``vertex_stride``-th vertex (the anchors), grouped into
    ``clusters`` by k-means in canonical space for the rays' body intervals."""

    def __init__(self, model: BodyModel, betas: np.ndarray, knn: int = 4, vertex_stride: int = 4,
                 clusters: int = 256) -> None:
        super().__init__()
        self.model = model
        self.knn = knn
        self.register_buffer("betas", torch.as_tensor(betas, dtype=torch.float32)[None])
        self.register_buffer("rest", torch.as_tensor(model.rest_vertices(betas), dtype=torch.float32))
        self.register_buffer("weights", model.smpl.lbs_weights.detach().float())
        self.register_buffer("ids", torch.arange(0, model.num_vertices, vertex_stride))
        self.register_buffer("anchor_weights", self.weights[self.ids].clone())
        rest_anchors = self.rest[self.ids].double().numpy()
        _, label = kmeans2(rest_anchors, clusters, minit="++", seed=0)
        self.register_buffer("cluster", torch.as_tensor(np.unique(label, return_inverse=True)[1]))

    def transforms(self, poses_root: torch.Tensor, poses_body: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
        """Per-joint canonical-to-world transforms (B, 24, 4, 4) of poses (B, 3), (B, 69), (B, 3)."""
        A = self.model._rigid(poses_root, poses_body, self.betas)[1]
        return A + _translation(trans)[:, None]

    def posed(self, A: torch.Tensor, vertex_ids: torch.Tensor) -> torch.Tensor:
        """Posed body vertices ``vertex_ids`` (B, K, 3) in the world, without SMPL's pose blend
        shapes."""
        M = torch.einsum("vj,bjrc->bvrc", self.weights[vertex_ids], A)
        return torch.einsum("bvrc,vc->bvr", M[..., :3, :3], self.rest[vertex_ids]) + M[..., :3, 3]

    def frames(self, A: torch.Tensor) -> PosedFrames:
        """Frames posed by transforms A (B, 24, 4, 4), ready for inverse LBS."""
        return PosedFrames(self, A)


class PosedFrames:
    """The transforms of B frames, the nearest-vertex search over each frame's posed anchors and
    the bounding spheres ``centres`` (B, K, 3), ``radii`` (B, K) of their clusters [m, world].
    Points carry the index (N,) of their frame."""

    def __init__(self, skin: Skinning, A: torch.Tensor) -> None:
        self.skin, self.A = skin, A
        self.anchors = skin.posed(A.detach(), skin.ids)  # (B, V', 3)
        B, k = A.shape[0], int(skin.cluster.max()) + 1
        count = torch.bincount(skin.cluster, minlength=k).to(self.anchors.dtype)[:, None]
        cluster = skin.cluster[None, :, None].expand(B, -1, 3)
        self.centres = torch.zeros(B, k, 3, device=A.device).scatter_add_(1, cluster, self.anchors) / count
        spread = (self.anchors - self.centres.gather(1, cluster)).norm(dim=-1)
        self.radii = torch.zeros(B, k, device=A.device).scatter_reduce_(
            1, skin.cluster[None].expand(B, -1), spread, "amax"
        )
        on_cpu = A.device.type == "cpu"
        self.trees = [cKDTree(a) for a in self.anchors.cpu().numpy()] if on_cpu else None

    def nearest(self, points: torch.Tensor, frame: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Indices (N, k) of the k nearest anchors of each point's ``frame`` (N,) to ``points``
        (N, 3), and their distances (N, k)."""
        k = self.skin.knn
        idx = torch.zeros(len(points), k, dtype=torch.long, device=points.device)
        dist = torch.zeros(len(points), k, dtype=points.dtype, device=points.device)
        x = points.detach()
        for b in torch.unique(frame).tolist():
            sel = torch.nonzero(frame == b).flatten()
            if self.trees is not None:
                d_b, i_b = self.trees[b].query(x[sel].numpy(), k)
                idx[sel], dist[sel] = torch.as_tensor(i_b), torch.as_tensor(d_b, dtype=points.dtype)
                continue
            for part in sel.split(16384):
                found = torch.cdist(x[part], self.anchors[b]).topk(k, dim=-1, largest=False)
                idx[part], dist[part] = found.indices, found.values
        return idx, dist

    def to_canonical(self, x_world: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
        """Canonical points (N, 3) of world points (N, 3) of frames ``frame`` (N,); differentiable
        in A and x."""
        idx, dist = self.nearest(x_world, frame)
        inv = 1.0 / (dist + 1e-4)
        w = torch.einsum("nk,nkj->nj", inv / inv.sum(-1, keepdim=True), self.skin.anchor_weights[idx])
        # blend as one product with every frame's transforms: weights outside the point's frame are 0
        B = self.A.shape[0]
        w_frames = (w[:, None] * F.one_hot(frame, B).to(w.dtype)[..., None]).reshape(len(w), B * 24)
        M = (w_frames @ self.A.reshape(B * 24, 16)).reshape(-1, 4, 4)
        return torch.einsum("nrc,nc->nr", _inverse3(M[:, :3, :3]), x_world - M[:, :3, 3])


MIN_DET = 1e-3  # blended skinning matrices' determinant floor (a rigid blend has 1)


def _inverse3(M: torch.Tensor) -> torch.Tensor:
    """Inverses (N, 3, 3) of 3×3 matrices (N, 3, 3) by the adjugate, the determinant kept at least
    ``MIN_DET`` from zero."""
    a, b, c = M[:, 0], M[:, 1], M[:, 2]
    adj = torch.stack([torch.cross(b, c, dim=-1), torch.cross(c, a, dim=-1), torch.cross(a, b, dim=-1)], -1)
    det = (a * adj[:, :, 0]).sum(-1)
    # blends of opposed bone rotations (a point between two limbs) can be near singular
    det = torch.where(det.abs() < MIN_DET, torch.full_like(det, MIN_DET), det)
    return adj / det[:, None, None]


def _translation(trans: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) matrices that are zero except for the translation column."""
    out = torch.zeros(trans.shape[0], 4, 4, dtype=trans.dtype, device=trans.device)
    out[:, :3, 3] = trans
    return out
