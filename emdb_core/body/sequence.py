"""SMPL sequences: the parameters of T frames in one frame of reference, what a fit reports about
itself, their posed joints/vertices, and the change of frame between world and camera.

Frames (``frame``): ``em`` (EM-local, stage 1), ``world`` (the reference's world: ARKit for fits
and releases, the studio for ground truth) and ``camera`` (OpenCV camera of each frame);
``T_cam_world`` (T, 4, 4) maps world into camera. Every fit, prediction, reference and release
record is one :class:`SmplSequence`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.geometry.camera import reroot
from emdb_core.geometry.rotations import aa_to_matrix
from emdb_core.io.artefacts import require

TIMINGS = ("seconds", "seconds_per_frame")
FRAMES = ("em", "world", "camera")


@dataclass
class SmplSequence:
    """``poses_root`` (T, 3), ``poses_body`` (T, 69) axis-angle [rad], ``trans`` (T, 3) [m],
    ``betas`` (10,) or (T, 10); ``gender`` of the body model; ``frame`` one of :data:`FRAMES`.

    A fit also has ``energies``: name (the paper's term) -> per-frame values (T,) of each weighted
    term at the end, and ``stats``: scalar facts (evaluations, seconds, ...); the wall-clock ones
    (:data:`TIMINGS`) are not stored in the artefact, which holds only what the inputs determine.
    Shapes are checked on construction; finiteness where the sequence is posed (a diverged fit is
    still a fit, and its checks say so)."""

    poses_root: np.ndarray
    poses_body: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    gender: str = "neutral"
    frame: str = "world"
    energies: dict[str, np.ndarray] = field(default_factory=dict)
    stats: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        T = len(self.poses_root)
        for name, shape in {"poses_root": (T, 3), "poses_body": (T, 69), "trans": (T, 3)}.items():
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != shape:
                raise ValueError(f"{name} must be {shape}, got {a.shape}")
            setattr(self, name, a)
        self.betas = np.asarray(self.betas, dtype=np.float64)
        if self.betas.shape not in ((10,), (T, 10)):
            raise ValueError(f"betas must be (10,) or ({T}, 10), got {self.betas.shape}")
        if self.frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {self.frame!r}")

    @property
    def n_frames(self) -> int:
        return len(self.poses_root)

    @property
    def objective(self) -> float:
        """Sum over frames and terms of the weighted energies."""
        return float(sum(v.sum() for v in self.energies.values()))

    def finite(self) -> bool:
        return all(bool(np.isfinite(a).all()) for a in (self.poses_root, self.poses_body, self.trans, self.betas))

    def select(self, frames: np.ndarray) -> SmplSequence:
        """The frames ``frames`` (indices, a slice or a boolean mask), energies included."""
        b = self.betas if self.betas.ndim == 1 else self.betas[frames]
        return replace(self, poses_root=self.poses_root[frames], poses_body=self.poses_body[frames],
                       trans=self.trans[frames], betas=b, energies={k: v[frames] for k, v in self.energies.items()})

    def arrays(self) -> dict[str, np.ndarray]:
        """Flat arrays for an ``.npz`` artefact."""
        out = {"poses_root": self.poses_root, "poses_body": self.poses_body, "trans": self.trans, "betas": self.betas,
               "gender": np.asarray(self.gender), "frame": np.asarray(self.frame)}
        out.update({f"energy_{k}": v for k, v in self.energies.items()})
        out.update({f"stat_{k}": np.float64(v) for k, v in self.stats.items() if k not in TIMINGS})
        return out

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> SmplSequence:
        """The inverse of :meth:`arrays`; raises ``KeyError`` naming a missing array."""
        require(a, ("poses_root", "poses_body", "trans", "betas", "gender", "frame"))
        return cls(a["poses_root"], a["poses_body"], a["trans"], a["betas"], str(a["gender"]), str(a["frame"]),
                   {k[7:]: a[k] for k in a if k.startswith("energy_")},
                   {k[5:]: float(a[k]) for k in a if k.startswith("stat_")})

    @classmethod
    def load(cls, path: str | os.PathLike) -> SmplSequence:
        """Read an artefact written from :meth:`arrays`."""
        with np.load(path, allow_pickle=False) as z:
            return cls.from_arrays({k: z[k] for k in z.files})


@dataclass
class Posed:
    """``joints`` (T, 24, 3) [m], ``vertices`` (T, V, 3) [m], ``rot_global`` (T, 24, 3, 3)."""

    joints: np.ndarray
    vertices: np.ndarray
    rot_global: np.ndarray

    def transformed(self, T: np.ndarray) -> Posed:
        """Each frame moved by the rigid transform ``T`` (T, 4, 4) (e.g. world -> camera)."""
        R, t = T[:, :3, :3], T[:, None, :3, 3]

        def move(x: np.ndarray) -> np.ndarray:
            return np.einsum("tij,tnj->tni", R, x) + t

        return Posed(move(self.joints), move(self.vertices), R[:, None] @ self.rot_global)


ModelFor = Callable[[str], BodyModel]


def pose(seq: SmplSequence, model_for: ModelFor) -> Posed:
    """Posed joints, vertices and global rotations with the body model of the sequence's gender;
    ``ValueError`` for non-finite parameters."""
    if not seq.finite():
        raise ValueError(f"cannot pose a {seq.frame}-frame SMPL sequence with non-finite parameters")
    o = numpy_forward(model_for(seq.gender), seq.poses_root, seq.poses_body, seq.trans, seq.betas)
    return Posed(o["joints"], o["vertices"], o["rot_global"])


def world_to_camera(seq: SmplSequence, T_cam_world: np.ndarray, model_for: ModelFor) -> SmplSequence:
    """The same bodies expressed in the camera frame of each frame: the root rotation turns with
    the camera and the translation absorbs the rotation about the rest pelvis J_0(β)."""
    if seq.frame != "world":
        raise ValueError(f"expected a world-frame sequence, got {seq.frame!r}")
    j0 = rest_pelvis(model_for(seq.gender), np.broadcast_to(seq.betas, (seq.n_frames, 10)))
    root, trans = reroot(T_cam_world[:, :3, :3], T_cam_world[:, :3, 3], aa_to_matrix(seq.poses_root), seq.trans, j0)
    return SmplSequence(root, seq.poses_body, trans, seq.betas, seq.gender, "camera")


def rest_pelvis(model: BodyModel, betas: np.ndarray) -> np.ndarray:
    """Rest-pose pelvis J_0(β) (..., 3) [m] for betas (..., 10): linear in β, so one product."""
    smpl = model.smpl
    w = smpl.J_regressor[0].double()
    base = (w @ smpl.v_template.double()).cpu().numpy()
    dirs = torch.einsum("v,vcl->cl", w, smpl.shapedirs.double()).cpu().numpy()
    return base + np.asarray(betas, np.float64) @ dirs.T
