"""Squared distance of points to the closest triangle of a mesh (E_pcl's d(·)), differentiable in
the mesh vertices.

The closest face of each point is chosen without gradients (a k-d tree over the vertices gives
candidate faces around the ``k`` nearest vertices, then the exact distance picks one); the
distance to that face — to its plane when the projection falls inside, else to the nearest edge
or vertex — is then evaluated with gradients. Re-selecting the faces after the mesh moves is the
caller's choice (every iteration in the paper recipe, every refresh in the fast solver).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from scipy.spatial import cKDTree


def _segment_sq(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    ab = b - a
    t = ((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-18)
    return (p - a - t.clamp(0.0, 1.0)[..., None] * ab).square().sum(-1)


def point_triangle_sq(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Squared distance (...,) [m²] of points p (..., 3) to triangles (a, b, c) (..., 3) each."""
    e0, e1, w = b - a, c - a, p - a
    d00, d01, d11 = (e0 * e0).sum(-1), (e0 * e1).sum(-1), (e1 * e1).sum(-1)
    d20, d21 = (w * e0).sum(-1), (w * e1).sum(-1)
    denom = (d00 * d11 - d01 * d01).clamp_min(1e-24)
    v = (d11 * d20 - d01 * d21) / denom
    u = (d00 * d21 - d01 * d20) / denom
    inside = (v >= 0) & (u >= 0) & (v + u <= 1)
    n = torch.linalg.cross(e0, e1, dim=-1)
    plane = (w * n).sum(-1).square() / (n * n).sum(-1).clamp_min(1e-24)
    edge = torch.minimum(torch.minimum(_segment_sq(p, a, b), _segment_sq(p, b, c)), _segment_sq(p, c, a))
    return torch.where(inside, plane, edge)


class ClosestFaces:
    """Closest-face selection on a fixed triangle list ``faces`` (F, 3) over ``n_vertices``."""

    def __init__(self, faces: np.ndarray, n_vertices: int, k: int = 3) -> None:
        self.faces = np.asarray(faces, dtype=np.int64)
        self.k = k
        order = np.argsort(self.faces.ravel(), kind="stable")
        vertex_of = self.faces.ravel()[order]
        counts = np.bincount(vertex_of, minlength=n_vertices)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        width = int(counts.max())
        slot = np.arange(len(order)) - starts[vertex_of]
        self.vertex_faces = np.repeat((order // 3)[starts][:, None], width, axis=1)  # pad with a real face
        self.vertex_faces[vertex_of, slot] = order // 3

    def select(self, points: np.ndarray, n_points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """Closest face ids (T, N) of points (T, N, 3) (the first ``n_points[t]`` valid) to meshes
        ``vertices`` (T, V, 3); padded entries get the candidate of the frame's first point."""
        T, N = points.shape[:2]
        near = np.zeros((T, N, self.k), dtype=np.int64)

        def nearest_vertices(t: int) -> None:
            n = int(n_points[t])
            if n:
                tree = cKDTree(vertices[t], balanced_tree=False, compact_nodes=False)  # faster to build
                near[t, :n] = tree.query(points[t, :n], k=self.k)[1].reshape(n, self.k)

        with ThreadPoolExecutor(max(1, torch.get_num_threads())) as pool:  # scipy builds and queries without the GIL
            list(pool.map(nearest_vertices, range(T)))
        cand = self.vertex_faces[near].reshape(T, N, -1)  # (T, N, C)
        tri = vertices[np.arange(T)[:, None, None, None], self.faces[cand]]  # (T, N, C, 3, 3)
        tri = torch.as_tensor(tri, dtype=torch.float32)
        p = torch.as_tensor(points, dtype=torch.float32)[:, :, None]
        d = point_triangle_sq(p, tri[..., 0, :], tri[..., 1, :], tri[..., 2, :])
        return np.take_along_axis(cand, d.argmin(dim=2).numpy()[..., None], axis=2)[..., 0]


def sparse_layout(faces: np.ndarray, face_ids: np.ndarray, fixed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's vertex subset for the triangles ``face_ids`` (B, N) of a mesh ``faces``
    (F, 3): the vertex ids (B, K), the ``fixed`` ids (L,) first and then the triangles' vertices
    (padded with a repeat), and the triangles' corners (B, N, 3) as positions in that subset."""
    corners = faces[face_ids]  # (B, N, 3)
    per_frame = [np.unique(c) for c in corners]
    width = max(len(u) for u in per_frame)
    ids = np.stack([np.concatenate([fixed, u, np.full(width - len(u), u[0])]) for u in per_frame])
    tri = np.stack([len(fixed) + np.searchsorted(u, c) for u, c in zip(per_frame, corners)])
    return ids, tri
