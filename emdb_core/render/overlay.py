"""The body drawn over the phone's RGB frames, and the release's side-by-side H.264 video.

Frames: camera-frame vertices (OpenCV: x right, y down, z forward) [m]; images (H, W, 3) uint8 RGB;
pixel centres at integer coordinates.

The overlay rasterises the mesh at a reduced resolution (long side at most ``raster_px``), shades
each face by the angle between its normal and the viewing ray, and samples the shaded layer and
its coverage bilinearly at the frame's pixels (the body's bounding box only), so the silhouette
edge comes out smooth. At the phone's full
1440×1920 this costs a few hundredths of a second per frame (``benchmarks/overlay.py``) against
about a second for rasterising every full-resolution pixel.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from emdb_core.atomic import atomic_path
from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.geometry.camera import project
from emdb_core.render.rasterizer import rasterize

BODY_RGB = np.array([120.0, 180.0, 255.0])
KEYPOINT_RGB = (255, 60, 40)
RASTER_PX = 480
VIDEO_MAX_HEIGHT = 960  # the release video's height cap [px]: the phone's 1920 halved


def scaled_intrinsics(K: np.ndarray, scale: float) -> np.ndarray:
    """Intrinsics (3, 3) of the image resized by ``scale`` (pixel centres kept: u' = (u + ½)s − ½)."""
    K_s = np.array(K, dtype=np.float64)
    K_s[:2, :2] *= scale
    K_s[:2, 2] = (K_s[:2, 2] + 0.5) * scale - 0.5
    return K_s


def _full_span(low: np.ndarray, scale: float, size: int) -> tuple[int, int]:
    """The full-resolution pixel range [start, stop) that low-resolution pixels ``low`` (and their
    bilinear neighbours) cover; u_full = (u_low + ½)/scale − ½."""
    start = int(np.floor((low.min() - 0.5) / scale - 0.5))
    stop = int(np.ceil((low.max() + 1.5) / scale - 0.5)) + 1
    return max(0, start), min(size, stop)


def overlay_body(rgb: np.ndarray, vertices_cam: np.ndarray, faces: np.ndarray, K: np.ndarray,
                 alpha: float = 0.6, raster_px: int = RASTER_PX, keypoints_px: np.ndarray | None = None) -> np.ndarray:
    """``rgb`` (H, W, 3) uint8 with the mesh (vertices (V, 3) [m, camera], ``faces`` (F, 3), intrinsics
    ``K`` of ``rgb``) blended on top; ``keypoints_px`` (J, 2) drawn as dots if given."""
    H, W = rgb.shape[:2]
    scale = min(1.0, raster_px / max(H, W))
    w, h = max(1, round(W * scale)), max(1, round(H * scale))
    frag = rasterize(vertices_cam, faces, scaled_intrinsics(K, w / W), w, h)
    out = rgb.copy()
    covered = frag.mask
    if covered.any():
        tri = vertices_cam[faces]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        view = tri.mean(1)
        shade = np.abs(np.einsum("fc,fc->f", normal, view)) / (
            np.linalg.norm(normal, axis=1) * np.linalg.norm(view, axis=1) + 1e-12)
        face_rgb = ((0.35 + 0.65 * shade)[:, None] * BODY_RGB).astype(np.uint8)
        colour = np.zeros((h, w, 3), np.uint8)
        colour[covered] = face_rgb[frag.face[covered]]
        grown = cv2.dilate(colour, np.ones((3, 3), np.uint8))  # edge pixels take the body's colour
        colour[~covered] = grown[~covered]
        colour = cv2.medianBlur(colour, 3)  # grazing faces hit by single pixels would speckle once upsampled
        rows, cols = np.nonzero(covered)
        (y0, y1), (x0, x1) = (_full_span(rows, h / H, H), _full_span(cols, w / W, W))
        sx, sy = w / W, h / H  # the crop's full-resolution pixels sampled bilinearly from the layer
        to_layer = np.array([[sx, 0.0, (x0 + 0.5) * sx - 0.5], [0.0, sy, (y0 + 0.5) * sy - 0.5]])
        size, flags = (x1 - x0, y1 - y0), cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        solid = cv2.morphologyEx(covered.astype(np.float32), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))  # pinholes
        weight = alpha * cv2.warpAffine(solid, to_layer, size, flags=flags)
        crop = np.ascontiguousarray(out[y0:y1, x0:x1])
        out[y0:y1, x0:x1] = cv2.blendLinear(
            crop, cv2.warpAffine(colour, to_layer, size, flags=flags), 1.0 - weight, weight
        )
    if keypoints_px is not None:
        radius = max(2, round(max(H, W) / 200))
        kp = np.asarray(keypoints_px, dtype=np.float64)
        inside = np.all(np.isfinite(kp), axis=1) & (kp[:, 0] > -0.5) & (kp[:, 0] < W - 0.5) & (kp[:, 1] > -0.5) \
            & (kp[:, 1] < H - 0.5)
        for x, y in kp[inside]:
            cv2.circle(out, (int(round(x)), int(round(y))), radius, KEYPOINT_RGB, -1, cv2.LINE_AA)
    return out


def fit_still(rgb: np.ndarray, model: BodyModel, poses_root: np.ndarray, poses_body: np.ndarray, trans: np.ndarray,
              betas: np.ndarray, T_cam_world: np.ndarray, K: np.ndarray, max_px: int = 640) -> np.ndarray:
    """One frame of a world-frame fit over its RGB ``rgb`` (H, W, 3): the mesh and its 24 joints
    (dots) posed from ``poses_root`` (3,), ``poses_body`` (69,) [rad], ``trans`` (3,) [m], ``betas``
    (10,), seen through ``T_cam_world`` (4, 4) and ``K``; scaled so its long side is at most ``max_px``."""
    posed = numpy_forward(model, poses_root[None], poses_body[None], trans[None], betas)
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    vertices_cam, joints_cam = posed["vertices"][0] @ R.T + t, posed["joints"][0] @ R.T + t
    still = overlay_body(rgb, vertices_cam, model.faces, K, keypoints_px=project(K, joints_cam))
    scale = min(1.0, max_px / max(still.shape[:2]))
    return still if scale == 1.0 else cv2.resize(still, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)


def write_side_by_side_video(path: str | os.PathLike, frames: Iterable[tuple[np.ndarray, np.ndarray]], fps: float,
                             max_height: int = VIDEO_MAX_HEIGHT) -> int:
    """Write (left, right) RGB frame pairs side by side as an H.264 MP4 (yuv420p, ``faststart``:
    browsers play it), scaled to at most ``max_height`` rows and even sides, atomically; returns
    the frame count. Unlike the other artefacts, the bytes are not reproducible: x264's output
    varied with the machine's load in our runs (the decoded frames agreed at 38 dB PSNR)."""
    path = Path(path)
    n = 0
    with atomic_path(path) as tmp:
        with av.open(str(tmp), mode="w", format="mp4", options={"movflags": "+faststart"}) as container:
            stream = None
            for left, right in frames:
                pair = np.concatenate([left, right], axis=1)
                if stream is None:
                    scale = min(1.0, max_height / pair.shape[0])
                    size = (2 * round(pair.shape[1] * scale / 2), 2 * round(pair.shape[0] * scale / 2))
                    rate = Fraction(fps).limit_denominator(1001)
                    stream = container.add_stream("libx264", rate=rate)
                    stream.time_base = 1 / rate
                    stream.width, stream.height, stream.pix_fmt = size[0], size[1], "yuv420p"
                    stream.options = {"preset": "veryfast", "crf": "23"}
                if pair.shape[1::-1] != size:
                    pair = cv2.resize(pair, size, interpolation=cv2.INTER_AREA)
                # BT.601 limited range, as players assume
                frame = av.VideoFrame.from_ndarray(cv2.cvtColor(np.ascontiguousarray(pair), cv2.COLOR_RGB2YUV_I420),
                                                   format="yuv420p")
                frame.pts = n  # in frames: the stream's time base is 1/rate
                container.mux(stream.encode(frame))
                n += 1
            if stream is None:
                raise ValueError(f"{path}: no frames to write")
            container.mux(stream.encode())
    return n
