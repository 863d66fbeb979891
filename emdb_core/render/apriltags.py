"""Rendering AprilTag 36h11 markers into calibrated camera images.

Tag frame (AprilTag's): origin at the tag centre, x right, y down as seen from the front, z into
the tag; the visible face looks along -z. ``size_m`` is the black square's edge length (what
pupil-apriltags calls ``tag_size``). OpenCV's DICT_APRILTAG_36h11 marker k is AprilTag's tag k
rotated by 180°, so the bitmap is rotated back before rendering.
"""

from __future__ import annotations

import cv2
import numpy as np

from emdb_core.geometry.camera import project

_CELLS = 8  # 6x6 data + 1-cell black border on each side
_MARGIN = 1  # white cells around the black square


def tag_bitmap(tag_id: int, px_per_cell: int = 16) -> np.ndarray:
    """Tag image (uint8) with a white margin, AprilTag orientation."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    marker = cv2.aruco.generateImageMarker(d, tag_id, _CELLS * px_per_cell, borderBits=1)
    marker = np.rot90(marker, 2)
    return cv2.copyMakeBorder(np.ascontiguousarray(marker), *(4 * [_MARGIN * px_per_cell]),
                              cv2.BORDER_CONSTANT, value=255)


def render_tags(image: np.ndarray, tags: list[tuple[int, np.ndarray]], K: np.ndarray, T_cam_world: np.ndarray,
                size_m: float, min_facing: float = 0.25) -> np.ndarray:
    """Draw tags (id, T_world_tag (4, 4)) into a grayscale ``image`` seen by camera ``T_cam_world``;
    far tags first, tags seen edge-on (cosine below ``min_facing``) or behind the camera skipped."""
    out = image.astype(np.float32)
    h, w = image.shape
    half = 0.5 * size_m * (_CELLS + 2 * _MARGIN) / _CELLS
    corners_tag = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    drawn = []
    for tag_id, T_world_tag in tags:
        T = T_cam_world @ T_world_tag
        p = corners_tag @ T[:3, :3].T + T[:3, 3]
        normal_towards_viewer = -T[:3, 2]
        facing = float(normal_towards_viewer @ (-T[:3, 3]) / np.linalg.norm(T[:3, 3]))
        if p[:, 2].min() < 0.1 or facing < min_facing:
            continue
        drawn.append((T[2, 3], tag_id, p))
    for _, tag_id, p in sorted(drawn, key=lambda x: -x[0]):
        uv = project(K, p)
        bmp = tag_bitmap(tag_id)
        s = bmp.shape[0]
        src = np.array([[-0.5, -0.5], [s - 0.5, -0.5], [s - 0.5, s - 0.5], [-0.5, s - 0.5]], np.float32)
        H = cv2.getPerspectiveTransform(src, uv.astype(np.float32))
        warped = cv2.warpPerspective(bmp.astype(np.float32), H, (w, h), flags=cv2.INTER_AREA)
        cover = cv2.warpPerspective(np.ones_like(bmp, np.float32), H, (w, h), flags=cv2.INTER_LINEAR)
        out = out * (1 - cover) + warped * cover
    return np.clip(out, 0, 255).astype(np.uint8)
