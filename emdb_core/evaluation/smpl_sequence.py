"""SMPL sequences to evaluate: parameters, their posed joints/vertices, and the change of frame
between world and camera.

Frames: ``world`` (the reference's world: ARKit for fits and releases, the studio for ground truth)
and ``camera`` (OpenCV camera of each frame); ``T_cam_world`` (T, 4, 4) maps world into camera.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.geometry.rotations import aa_to_matrix, matrix_to_aa


@dataclass
class SmplSequence:
    """``poses_root`` (T, 3), ``poses_body`` (T, 69) axis-angle [rad], ``trans`` (T, 3) [m],
    ``betas`` (10,) or (T, 10); ``gender`` of the body model; ``frame`` "world", "camera" or
    "em" (EM-local, stage 1)."""

    poses_root: np.ndarray
    poses_body: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    gender: str = "neutral"
    frame: str = "world"

    def __post_init__(self) -> None:
        T = len(self.poses_root)
        shapes = {"poses_root": (T, 3), "poses_body": (T, 69), "trans": (T, 3)}
        for name, shape in shapes.items():
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be finite {shape}, got {a.shape}")
            setattr(self, name, a)
        self.betas = np.asarray(self.betas, dtype=np.float64)
        if self.betas.shape not in ((10,), (T, 10)) or not np.all(np.isfinite(self.betas)):
            raise ValueError(f"betas must be finite (10,) or ({T}, 10), got {self.betas.shape}")

    @property
    def n_frames(self) -> int:
        return len(self.poses_root)

    def select(self, frames: np.ndarray) -> "SmplSequence":
        """The frames ``frames`` (indices or a boolean mask)."""
        b = self.betas if self.betas.ndim == 1 else self.betas[frames]
        return SmplSequence(self.poses_root[frames], self.poses_body[frames], self.trans[frames], b, self.gender,
                            self.frame)


@dataclass
class Posed:
    """``joints`` (T, 24, 3) [m], ``vertices`` (T, V, 3) [m], ``rot_global`` (T, 24, 3, 3)."""

    joints: np.ndarray
    vertices: np.ndarray
    rot_global: np.ndarray

    def transformed(self, T: np.ndarray) -> "Posed":
        """Each frame moved by the rigid transform ``T`` (T, 4, 4) (e.g. world -> camera)."""
        R, t = T[:, :3, :3], T[:, None, :3, 3]
        move = lambda x: np.einsum("tij,tnj->tni", R, x) + t  # noqa: E731
        return Posed(move(self.joints), move(self.vertices), R[:, None] @ self.rot_global)


ModelFor = Callable[[str], BodyModel]


def pose(seq: SmplSequence, model_for: ModelFor) -> Posed:
    """Posed joints, vertices and global rotations with the body model of the sequence's gender."""
    o = numpy_forward(model_for(seq.gender), seq.poses_root, seq.poses_body, seq.trans, seq.betas)
    return Posed(o["joints"], o["vertices"], o["rot_global"])


def world_to_camera(seq: SmplSequence, T_cam_world: np.ndarray, model_for: ModelFor) -> SmplSequence:
    """The same bodies expressed in the camera frame of each frame: the root rotation turns with
    the camera and the translation absorbs the rotation about the rest pelvis J_0(β)."""
    if seq.frame != "world":
        raise ValueError(f"expected a world-frame sequence, got {seq.frame!r}")
    j0 = rest_pelvis(model_for(seq.gender), np.broadcast_to(seq.betas, (seq.n_frames, 10)))
    R_c, t_c = T_cam_world[:, :3, :3], T_cam_world[:, :3, 3]
    root = matrix_to_aa(R_c @ aa_to_matrix(seq.poses_root))
    trans = np.einsum("tij,tj->ti", R_c, j0 + seq.trans) + t_c - j0
    return SmplSequence(root, seq.poses_body, trans, seq.betas, seq.gender, "camera")


def rest_pelvis(model: BodyModel, betas: np.ndarray) -> np.ndarray:
    """Rest-pose pelvis J_0(β) (T, 3) [m] for betas (T, 10): linear in β, so one product."""
    smpl = model.smpl
    w = smpl.J_regressor[0].double()
    base = (w @ smpl.v_template.double()).cpu().numpy()
    dirs = torch.einsum("v,vcl->cl", w, smpl.shapedirs.double()).cpu().numpy()
    return base + np.asarray(betas, np.float64) @ dirs.T
