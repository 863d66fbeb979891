"""A fitted SMPL sequence plus what the fit reports about itself."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np


TIMINGS = ("seconds", "seconds_per_frame")


@dataclass
class BodyFit:
    """SMPL parameters of T frames in ``frame`` ("em": EM-local, "world": the phone's ARKit frame):
    ``poses_root`` (T, 3), ``poses_body`` (T, 69) axis-angle [rad], ``trans`` (T, 3) [m],
    ``betas`` (10,); ``energies`` name -> per-frame values (T,) of each weighted term at the end;
    ``stats`` scalar facts (evaluations, seconds, ...); the wall-clock ones (:data:`TIMINGS`) are
    not stored in the artefact, which holds only what the inputs determine."""

    poses_root: np.ndarray
    poses_body: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    frame: str
    energies: dict[str, np.ndarray] = field(default_factory=dict)
    stats: dict[str, float] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.poses_root)

    @property
    def objective(self) -> float:
        """Sum over frames and terms of the weighted energies."""
        return float(sum(v.sum() for v in self.energies.values()))

    def arrays(self) -> dict[str, np.ndarray]:
        """Flat arrays for an ``.npz`` artefact."""
        out = {"poses_root": self.poses_root, "poses_body": self.poses_body, "trans": self.trans, "betas": self.betas,
               "frame": np.asarray(self.frame)}
        out.update({f"energy_{k}": v for k, v in self.energies.items()})
        out.update({f"stat_{k}": np.float64(v) for k, v in self.stats.items() if k not in TIMINGS})
        return out

    @classmethod
    def load(cls, path: str | os.PathLike) -> "BodyFit":
        """Read an artefact written from :meth:`arrays`."""
        with np.load(path, allow_pickle=False) as z:
            return cls.from_arrays({k: z[k] for k in z.files})

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> "BodyFit":
        return cls(a["poses_root"], a["poses_body"], a["trans"], a["betas"], str(a["frame"]),
                   {k[7:]: a[k] for k in a if k.startswith("energy_")},
                   {k[5:]: float(a[k]) for k in a if k.startswith("stat_")})
