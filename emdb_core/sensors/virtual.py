"""Anchor frames and virtual sensor measurements (torch, differentiable; used by the simulator and
by the fitting losses alike).

Anchor frame (columns of R̃): x = unit tangent from the anchor towards the helper vertex
(projected orthogonal to the normal), z = area-weighted vertex normal, y = z × x.
A sensor is the anchor composed with its skin-to-sensor offset (v_s, Q_s):
``p = p̃ + R̃ v_s`` and ``R = R̃ Q_s``.
"""

from __future__ import annotations

import numpy as np
import torch

from emdb_core.sensors.placement import Anchor


class AnchorSet:
    """Vertex bookkeeping for a list of anchors, so only the needed vertices are posed."""

    def __init__(self, anchors: list[Anchor]) -> None:
        self.names = [a.name for a in anchors]
        ids = np.unique(np.concatenate([np.r_[a.anchor, a.helper, a.faces.ravel()] for a in anchors]))
        self.vertex_ids = ids
        local = {int(v): i for i, v in enumerate(ids)}
        self.anchor_local = torch.tensor([local[a.anchor] for a in anchors])
        self.helper_local = torch.tensor([local[a.helper] for a in anchors])
        n_f = max(len(a.faces) for a in anchors)
        fl = np.zeros((len(anchors), n_f, 3), dtype=np.int64)
        fmask = np.zeros((len(anchors), n_f), dtype=bool)
        for i, a in enumerate(anchors):
            fl[i, : len(a.faces)] = np.vectorize(local.get)(a.faces)
            fmask[i, : len(a.faces)] = True
        self.faces_local = torch.as_tensor(fl)
        self.faces_mask = torch.as_tensor(fmask)

    def frames(self, v_sub: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Anchor positions (B, S, 3) and orientations (B, S, 3, 3) from posed ``v_sub`` (B, K, 3)
        holding the vertices :attr:`vertex_ids` in order."""
        dev = v_sub.device
        p = v_sub.index_select(1, self.anchor_local.to(dev))
        helper = v_sub.index_select(1, self.helper_local.to(dev))
        corners = self.faces_local.view(-1).to(dev)
        tri = v_sub.index_select(1, corners).view(-1, *self.faces_local.shape, 3)  # (B, S, F, 3, 3)
        fn = torch.linalg.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :], dim=-1)
        n = (fn * self.faces_mask.to(device=dev, dtype=fn.dtype)[None, :, :, None]).sum(dim=2)
        return p, anchor_frame(n, helper - p)


def anchor_frame(normal: torch.Tensor, towards_helper: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) with columns x (tangent), y = z × x, z (unit normal)."""
    z = torch.nn.functional.normalize(normal, dim=-1)
    x = towards_helper - (towards_helper * z).sum(-1, keepdim=True) * z
    x = torch.nn.functional.normalize(x, dim=-1)
    y = torch.linalg.cross(z, x, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def apply_offsets(p_anchor: torch.Tensor, R_anchor: torch.Tensor, v_offset: torch.Tensor,
                  Q_offset: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Virtual sensors: ``p = p̃ + R̃ v`` (..., 3) and ``R = R̃ Q`` (..., 3, 3).
    Offsets broadcast: (S, 3)/(S, 3, 3) or per frame (B, S, 3)/(B, S, 3, 3)."""
    p = p_anchor + torch.einsum("...ij,...j->...i", R_anchor, v_offset.expand_as(p_anchor))
    return p, R_anchor @ Q_offset


def to_frame(
    p: torch.Tensor, R: torch.Tensor, p_ref: torch.Tensor, R_ref: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Express poses (p (..., S, 3), R (..., S, 3, 3)) relative to a reference pose (..., 3)/(..., 3, 3),
    e.g. world sensors -> EM-local (relative to the source)."""
    Rt = R_ref.transpose(-1, -2)
    return torch.einsum("...ij,...sj->...si", Rt, p - p_ref[..., None, :]), Rt[..., None, :, :] @ R
