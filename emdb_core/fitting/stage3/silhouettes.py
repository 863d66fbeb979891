"""Silhouette agreement with the person masks: intersection over union of a fit's projected SMPL
mesh (or a rendered opacity) and the mask, per frame."""

from __future__ import annotations

import numpy as np

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import SmplSequence
from emdb_core.geometry.camera import invert_rigid
from emdb_core.render.rasterizer import rasterize


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """|a ∧ b| / |a ∨ b| of two boolean masks (1 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def mesh_masks(model: BodyModel, fit: SmplSequence, frames: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
               size: tuple[int, int]) -> np.ndarray:
    """Masks (N, H, W) of the fitted mesh of ``frames`` (N,) seen by cameras ``T_world_cam`` (N, 4, 4)
    with intrinsics K at ``size`` (width, height)."""
    body = numpy_forward(model, fit.poses_root[frames], fit.poses_body[frames], fit.trans[frames], fit.betas)
    T_cam_world = invert_rigid(T_world_cam)
    out = []
    for v, T in zip(body["vertices"], T_cam_world):
        out.append(rasterize(v @ T[:3, :3].T + T[:3, 3], model.faces, K, *size).mask)
    return np.stack(out)
