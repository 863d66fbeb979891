"""Apriltag poses in the studio frame from calibrated multi-camera images.

Per frame and tag: both planar-PnP (IPPE) solutions of the most confident views seed a
refinement of the reprojection error of the tag's four corners in all views that see it
(``least_squares``, Huber loss on pixels); the best fit wins.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares

from emdb_core.calibration.apriltag_detection import TagDetection, TagDetector, tag_corners
from emdb_core.geometry.camera import invert_rigid, project, rigid, transform
from emdb_core.io.errors import InputFileError
from emdb_core.io.images import read_image
from emdb_core.io.studio import StudioCamera


@dataclass
class TagTrack:
    """``T_world_tag`` (n_frames, n_tags, 4, 4), NaN where no camera saw the tag; ``views`` (n_frames,
    n_tags) cameras used; ``rms_px`` (n_frames, n_tags) corner reprojection RMS; ``tag_ids`` (n_tags,)."""

    tag_ids: list[int]
    T_world_tag: np.ndarray
    views: np.ndarray
    rms_px: np.ndarray

    def seen(self) -> np.ndarray:
        return np.isfinite(self.T_world_tag[..., 0, 0])


def _project(cam: StudioCamera, T_world_tag: np.ndarray, corners: np.ndarray) -> np.ndarray:
    return project(cam.K, transform(cam.T_cam_world @ T_world_tag, corners))


def refine_tag_pose(observations: list[tuple[StudioCamera, TagDetection]], size_m: float,
                    seed_views: int = 2) -> tuple[np.ndarray, float]:
    """Pose (4, 4) of one tag from its detections, and the corner RMS [px].

    The two planar-PnP (IPPE) solutions of the most confident views (up to ``seed_views``) are
    scored by their reprojection error in all views, so other views settle the mirror ambiguity;
    with several views the best seed is refined over all of them."""
    model = tag_corners(size_m)
    ranked = sorted(observations, key=lambda o: -o[1].margin)

    def residual(x: np.ndarray) -> np.ndarray:
        T = rigid(cv2.Rodrigues(x[:3])[0], x[3:])
        return np.concatenate([(_project(cam, T, model) - det.corners_px).ravel() for cam, det in ranked])

    seeds = [invert_rigid(cam.T_cam_world) @ rigid(R, t) for cam, det in ranked[:seed_views] for R, t in det.poses]
    xs = [np.concatenate([cv2.Rodrigues(T0[:3, :3])[0].ravel(), T0[:3, 3]]) for T0 in seeds]
    x = min(xs, key=lambda x0: float(np.sum(residual(x0) ** 2)))
    if len(ranked) > 1:
        x = least_squares(
            residual, x, loss="huber", f_scale=1.0, x_scale=np.r_[0.01, 0.01, 0.01, 0.001, 0.001, 0.001]
        ).x
    return rigid(cv2.Rodrigues(x[:3])[0], x[3:]), float(np.sqrt(np.mean(residual(x) ** 2)))


def track_tags(image_root: Path, cameras: list[StudioCamera], n_frames: int, tag_ids: list[int], size_m: float,
               progress: Callable[[int, int], None] | None = None, quad_decimate: float = 2.0) -> TagTrack:
    """Track ``tag_ids`` through ``image_root/cam*/%05d.jpg`` over ``n_frames`` frames. Detection
    runs on images decimated by ``quad_decimate``; corners are refined at full resolution."""
    n_tags = len(tag_ids)
    T = np.full((n_frames, n_tags, 4, 4), np.nan)
    views = np.zeros((n_frames, n_tags), int)
    rms = np.full((n_frames, n_tags), np.nan)
    col = {t: k for k, t in enumerate(tag_ids)}
    with TagDetector(quad_decimate=quad_decimate) as detector:
        for i in range(n_frames):
            obs: dict[int, list] = {}
            for cam in cameras:
                path = image_root / cam.name / f"{i:05d}.jpg"
                img = read_image(path, gray=True)
                if img.shape != (cam.height, cam.width):
                    raise InputFileError(path, f"image is {img.shape[1]}x{img.shape[0]}, camera says "
                                               f"{cam.width}x{cam.height}")
                for det in detector.detect(img, cam.K, size_m):
                    if det.tag_id in col:
                        obs.setdefault(det.tag_id, []).append((cam, det))
            for tag_id, o in obs.items():
                k = col[tag_id]
                T[i, k], rms[i, k] = refine_tag_pose(o, size_m)
                views[i, k] = len(o)
            if progress is not None:
                progress(i + 1, n_frames)
    return TagTrack(list(tag_ids), T, views, rms)
