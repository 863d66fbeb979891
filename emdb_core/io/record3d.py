"""Record3D ``.r3d`` archives (and their unzipped folders).

Layout: ``metadata`` (JSON: ``K`` 9 numbers column-major, ``w``/``h`` RGB size, ``dw``/``dh`` depth
size, ``fps``, ``poses`` per frame ``[qx, qy, qz, qw, tx, ty, tz]`` camera-to-world in ARKit's
frame: y up, camera looking down -z), ``rgbd/{i}.jpg``, ``rgbd/{i}.depth`` (LZFSE float32 metres,
dh x dw), ``rgbd/{i}.conf`` (LZFSE uint8 0-2).
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import lzfse
import numpy as np

from emdb_core.atomic import atomic_path
from emdb_core.geometry.camera import gl_to_cv_pose, invert_rigid
from emdb_core.geometry.rotations import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from emdb_core.io.errors import InputFileError


@dataclass
class R3DMeta:
    """``K`` (3, 3) intrinsics of the RGB image; ``T_world_cam_gl`` (N, 4, 4) ARKit poses."""

    K: np.ndarray
    width: int
    height: int
    depth_width: int
    depth_height: int
    fps: float
    T_world_cam_gl: np.ndarray

    def to_json(self) -> dict:
        q = matrix_to_quat_wxyz(self.T_world_cam_gl[:, :3, :3])
        poses = np.concatenate([q[:, 1:], q[:, :1], self.T_world_cam_gl[:, :3, 3]], axis=1)
        return {"K": self.K.T.ravel().tolist(), "w": self.width, "h": self.height, "dw": self.depth_width,
                "dh": self.depth_height, "fps": self.fps, "poses": poses.tolist(), "cameraType": 1}


def encode_depth(depth_m: np.ndarray) -> bytes:
    return lzfse.compress(np.ascontiguousarray(depth_m, dtype=np.float32).tobytes())


def encode_conf(conf: np.ndarray) -> bytes:
    return lzfse.compress(np.ascontiguousarray(conf, dtype=np.uint8).tobytes())


class R3DWriter:
    """Streams frames into an ``.r3d`` zip; the archive appears atomically on :meth:`close`. Use it
    as a context manager so that a failure before ``close`` leaves no partial archive behind."""

    def __init__(self, path: str | os.PathLike, jpeg_quality: int = 90) -> None:
        self.path = Path(path)
        self._ctx = atomic_path(self.path)
        self._tmp = self._ctx.__enter__()
        self._zip = zipfile.ZipFile(self._tmp, "w", zipfile.ZIP_STORED)
        self.quality = jpeg_quality
        self.n = 0

    def add(self, rgb: np.ndarray, depth_m: np.ndarray, conf: np.ndarray) -> None:
        ok, jpg = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        self._put(f"rgbd/{self.n}.jpg", jpg.tobytes())
        self._put(f"rgbd/{self.n}.depth", encode_depth(depth_m))
        self._put(f"rgbd/{self.n}.conf", encode_conf(conf))
        self.n += 1

    def _put(self, name: str, data: bytes) -> None:
        # a fixed entry date keeps archives byte-identical for identical content
        self._zip.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), data)

    def close(self, meta: R3DMeta) -> None:
        if len(meta.T_world_cam_gl) != self.n:
            raise ValueError(f"{self.path}: {self.n} frames written but {len(meta.T_world_cam_gl)} poses")
        self._put("metadata", json.dumps(meta.to_json()).encode())
        self._zip.close()
        self._ctx.__exit__(None, None, None)
        self._ctx = None

    def __enter__(self) -> R3DWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._ctx is not None:  # not closed: discard the temporary archive
            self._zip.close()
            self._ctx.__exit__(exc_type or RuntimeError, exc, tb)
            self._ctx = None


def poses_to_matrices(poses: np.ndarray) -> np.ndarray:
    """Record3D/ARKit poses (N, 7) ``[qx, qy, qz, qw, tx, ty, tz]`` to camera-to-world (N, 4, 4)
    in ARKit's (OpenGL) camera convention."""
    T = np.tile(np.eye(4), (len(poses), 1, 1))
    T[:, :3, :3] = quat_wxyz_to_matrix(np.concatenate([poses[:, 3:4], poses[:, :3]], axis=1))
    T[:, :3, 3] = poses[:, 4:]
    return T


class R3DReader:
    """Validated access to an ``.r3d`` archive or its unzipped folder."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            self._zip = None
            names = {str(p.relative_to(self.path)) for p in self.path.rglob("*") if p.is_file()}
        elif self.path.is_file():
            try:
                self._zip = zipfile.ZipFile(self.path)
            except zipfile.BadZipFile:
                raise InputFileError(self.path, "not a zip archive (corrupt or truncated .r3d)") from None
            names = set(self._zip.namelist())
        else:
            raise InputFileError(self.path, "file not found")
        if "metadata" not in names:
            raise InputFileError(self.path, "missing entry", "metadata")
        self.meta = self._parse_meta(self._read("metadata"))
        n = len(self.meta.T_world_cam_gl)
        for i in range(n):
            for ext in ("jpg", "depth", "conf"):
                if f"rgbd/{i}.{ext}" not in names:
                    raise InputFileError(self.path, "missing entry", f"rgbd/{i}.{ext}")
        self.n_frames = n

    def _read(self, name: str) -> bytes:
        try:
            return self._zip.read(name) if self._zip else (self.path / name).read_bytes()
        except Exception as exc:  # noqa: BLE001 - zipfile and the file system fail in many ways on a damaged archive
            raise InputFileError(self.path, f"cannot read ({exc})", name) from None

    def _parse_meta(self, raw: bytes) -> R3DMeta:
        try:
            m = json.loads(raw)
            K = np.asarray(m["K"], dtype=np.float64).reshape(3, 3).T
            poses = np.asarray(m["poses"], dtype=np.float64)
            w, h, dw, dh, fps = int(m["w"]), int(m["h"]), int(m["dw"]), int(m["dh"]), float(m["fps"])
        except Exception as exc:  # noqa: BLE001 - any malformed metadata field is the same bad file
            raise InputFileError(self.path, f"malformed metadata ({type(exc).__name__}: {exc})", "metadata") from None
        if poses.ndim != 2 or poses.shape[1] != 7 or not np.all(np.isfinite(poses)):
            raise InputFileError(self.path, f"poses must be finite (N, 7), got {poses.shape}", "metadata.poses")
        if min(w, h, dw, dh) <= 0 or fps <= 0 or not np.all(np.isfinite(K)):
            raise InputFileError(self.path, "non-positive sizes/fps or non-finite K", "metadata")
        # Every intrinsic that later divides or indexes: a pinhole with positive focal lengths, no
        # skew and its principal point inside the image.
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise InputFileError(self.path, f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}",
                                 "metadata.K")
        if K[0, 1] != 0 or K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
            raise InputFileError(self.path, f"not a pinhole intrinsic matrix (K = {K.tolist()})", "metadata.K")
        if not (0 <= K[0, 2] <= w and 0 <= K[1, 2] <= h):
            raise InputFileError(self.path, f"principal point ({K[0, 2]}, {K[1, 2]}) outside the {w}x{h} image",
                                 "metadata.K")
        return R3DMeta(K, w, h, dw, dh, fps, poses_to_matrices(poses))

    def T_cam_world(self) -> np.ndarray:
        """World-to-camera extrinsics (T, 4, 4) in OpenCV convention from the ARKit poses."""
        return invert_rigid(gl_to_cv_pose(self.meta.T_world_cam_gl))

    def rgb_jpeg(self, i: int) -> bytes:
        """The stored JPEG bytes of frame ``i``, unchanged."""
        return self._read(f"rgbd/{i}.jpg")

    def rgb(self, i: int) -> np.ndarray:
        """RGB frame ``i`` (h, w, 3) uint8."""
        name = f"rgbd/{i}.jpg"
        img = cv2.imdecode(np.frombuffer(self.rgb_jpeg(i), np.uint8), cv2.IMREAD_COLOR)
        if img is None or img.shape[:2] != (self.meta.height, self.meta.width):
            raise InputFileError(self.path, "undecodable or wrongly sized JPEG", name)
        return img[..., ::-1]

    def _lzfse(self, name: str, dtype, shape) -> np.ndarray:
        try:
            raw = lzfse.decompress(self._read(name))
        except Exception as exc:  # noqa: BLE001 - the LZFSE decoder fails in many ways on damaged bytes
            raise InputFileError(self.path, f"LZFSE decoding failed ({exc})", name) from None
        arr = np.frombuffer(raw, dtype)
        if arr.size != shape[0] * shape[1]:
            raise InputFileError(self.path, f"{arr.size} values, expected {shape[0]}x{shape[1]}", name)
        return arr.reshape(shape)

    def depth(self, i: int) -> np.ndarray:
        """Depth (dh, dw) float32 metres (0 = no measurement)."""
        d = self._lzfse(f"rgbd/{i}.depth", np.float32, (self.meta.depth_height, self.meta.depth_width))
        return np.where(np.isfinite(d), d, 0.0).astype(np.float32)

    def confidence(self, i: int) -> np.ndarray:
        """Depth confidence (dh, dw) uint8 in {0, 1, 2}."""
        c = self._lzfse(f"rgbd/{i}.conf", np.uint8, (self.meta.depth_height, self.meta.depth_width))
        if c.max(initial=0) > 2:
            raise InputFileError(self.path, "confidence above 2", f"rgbd/{i}.conf")
        return c
