"""Studio data: calibrated studio cameras (JSON) and scan meshes (PLY/OBJ via trimesh)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from emdb_core.atomic import atomic_path, atomic_write_bytes
from emdb_core.io.errors import InputFileError


@dataclass
class StudioCamera:
    """OpenCV camera: ``K`` (3, 3), ``T_cam_world`` (4, 4) studio-world -> camera."""

    name: str
    K: np.ndarray
    T_cam_world: np.ndarray
    width: int
    height: int


def write_studio_cameras(path: str | os.PathLike, cameras: list[StudioCamera]) -> None:
    doc = {"convention": "opencv; T_cam_world maps studio-world points into the camera; metres",
           "cameras": [{"name": c.name, "K": c.K.tolist(), "T_cam_world": c.T_cam_world.tolist(),
                        "width": c.width, "height": c.height} for c in cameras]}
    atomic_write_bytes(path, json.dumps(doc, indent=1).encode())


def read_studio_cameras(path: str | os.PathLike) -> list[StudioCamera]:
    path = Path(path)
    try:
        doc = json.loads(path.read_bytes())
        cams = [StudioCamera(c["name"], np.asarray(c["K"], float), np.asarray(c["T_cam_world"], float),
                             int(c["width"]), int(c["height"])) for c in doc["cameras"]]
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except Exception as exc:  # noqa: BLE001 - any malformed field is the same bad file
        raise InputFileError(path, f"malformed studio calibration ({type(exc).__name__}: {exc})") from None
    for c in cams:
        if c.K.shape != (3, 3) or c.T_cam_world.shape != (4, 4):
            raise InputFileError(path, "K must be 3x3 and T_cam_world 4x4", f"cameras[{c.name}]")
        if not (np.all(np.isfinite(c.K)) and np.all(np.isfinite(c.T_cam_world))):
            raise InputFileError(path, "non-finite calibration", f"cameras[{c.name}]")
        R = c.T_cam_world[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-5:
            raise InputFileError(path, "rotation is not orthonormal", f"cameras[{c.name}].T_cam_world")
    return cams


def write_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle mesh (.ply binary or .obj), atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        trimesh.Trimesh(vertices, faces, process=False).export(tmp, file_type=path.suffix[1:])


def read_mesh(path: str | os.PathLike) -> trimesh.Trimesh:
    """Read a scan mesh; must have vertices and faces, all finite."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "file not found")
    try:
        mesh = trimesh.load(path, file_type=path.suffix[1:], force="mesh", process=False)
    except Exception as exc:  # noqa: BLE001 - trimesh's parsers fail in many ways on a bad mesh
        raise InputFileError(path, f"cannot parse mesh ({type(exc).__name__}: {exc})") from None
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise InputFileError(path, "mesh has no vertices or faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise InputFileError(path, "non-finite vertex coordinates", "vertices")
    return mesh
