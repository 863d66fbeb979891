"""ARKit phone poses recorded beside a studio recording (``arkit_poses.json``): Record3D's
``[qx, qy, qz, qw, tx, ty, tz]`` camera-to-world per frame, ARKit frame, OpenGL camera."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from emdb_core.geometry.camera import gl_to_cv_pose
from emdb_core.io.errors import InputFileError
from emdb_core.io.record3d import poses_to_matrices


def read_arkit_poses(path: str | os.PathLike, n_frames: int | None = None) -> np.ndarray:
    """``T_arkit_phone`` (N, 4, 4), OpenCV camera convention."""
    path = Path(path)
    try:
        poses = np.asarray(json.loads(path.read_text())["poses"], dtype=np.float64)
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise InputFileError(path, f"malformed ARKit poses ({type(exc).__name__}: {exc})", "poses") from None
    if poses.ndim != 2 or poses.shape[1] != 7 or not np.all(np.isfinite(poses)):
        raise InputFileError(path, f"poses must be finite (N, 7), got {poses.shape}", "poses")
    if n_frames is not None and len(poses) != n_frames:
        raise InputFileError(path, f"{len(poses)} poses for {n_frames} frames", "poses")
    return gl_to_cv_pose(poses_to_matrices(poses))
