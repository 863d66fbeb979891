"""The reference body drawn over the phone's RGB frames, and the release's side-by-side video."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from emdb_core.atomic import atomic_path
from emdb_core.render.rasterizer import rasterize

BODY_RGB = np.array([120.0, 180.0, 255.0])


def overlay_body(rgb: np.ndarray, vertices_cam: np.ndarray, faces: np.ndarray, K: np.ndarray,
                 alpha: float = 0.6) -> np.ndarray:
    """``rgb`` (H, W, 3) uint8 with the mesh (camera-frame vertices (V, 3) [m]) blended on top,
    shaded by the angle between the face normal and the viewing ray."""
    H, W = rgb.shape[:2]
    frag = rasterize(vertices_cam, faces, K, W, H)
    out = rgb.astype(np.float64)
    m = frag.mask
    if m.any():
        tri = vertices_cam[faces[frag.face[m]]]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        view = tri.mean(1)
        shade = np.abs(np.einsum("pc,pc->p", n, view)) / (np.linalg.norm(n, axis=1) * np.linalg.norm(view, axis=1) + 1e-12)
        colour = (0.35 + 0.65 * shade)[:, None] * BODY_RGB
        out[m] = (1 - alpha) * out[m] + alpha * colour
    return np.clip(out, 0, 255).astype(np.uint8)


def write_side_by_side_video(path: str | os.PathLike, frames: Iterable[tuple[np.ndarray, np.ndarray]], fps: float) -> int:
    """Write (left, right) RGB frame pairs side by side as an MP4 (MPEG-4 Part 2) atomically;
    returns the frame count."""
    path = Path(path)
    n = 0
    with atomic_path(path) as tmp:
        mp4 = tmp.with_suffix(".mp4")  # OpenCV picks the container from the extension
        writer = None
        try:
            for left, right in frames:
                pair = np.concatenate([left, right], axis=1)[..., ::-1]
                if writer is None:
                    writer = cv2.VideoWriter(str(mp4), cv2.VideoWriter_fourcc(*"mp4v"), fps, pair.shape[1::-1])
                    if not writer.isOpened():
                        raise OSError(f"{path}: OpenCV cannot open an MP4 writer")
                writer.write(np.ascontiguousarray(pair))
                n += 1
        finally:
            if writer is not None:
                writer.release()
        if n == 0:
            raise ValueError(f"{path}: no frames to write")
        os.replace(mp4, tmp)
    return n
