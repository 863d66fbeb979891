"""Apriltag 36h11 detection in one calibrated image (pupil-apriltags), in OpenCV conventions.

AprilTag puts pixel centres at +0.5 (OpenCV at 0): the principal point is shifted by +0.5 for the
detector and detected corners are shifted back by -0.5. The tag frame is AprilTag's (x right, y
down seen from the front, z into the tag).

pupil-apriltags' own finaliser frees the tag family before the detector that still refers to it,
which aborts the process now and then when the garbage collector runs it; :class:`TagDetector`
tears both down in the right order, deterministically (use it as a context manager).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pupil_apriltags import Detector

FAMILY = "tag36h11"


@dataclass
class TagDetection:
    """One tag in one image: ``corners_px`` (4, 2) OpenCV pixels in AprilTag's corner order,
    ``R_cam_tag`` (3, 3), ``t_cam_tag`` (3,) [m], detector ``margin`` and pose ``error``."""

    tag_id: int
    corners_px: np.ndarray
    R_cam_tag: np.ndarray
    t_cam_tag: np.ndarray
    margin: float
    error: float


class TagDetector:
    """Detects 36h11 tags; ``quad_decimate`` > 1 trades small-tag recall for speed."""

    def __init__(self, quad_decimate: float = 1.0, nthreads: int = 1) -> None:
        self._det = Detector(families=FAMILY, nthreads=nthreads, quad_decimate=quad_decimate, refine_edges=1)

    def detect(self, gray: np.ndarray, K: np.ndarray, tag_size_m: float) -> list[TagDetection]:
        """Tags in a uint8 grayscale image seen through OpenCV intrinsics ``K``."""
        params = (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)
        out = []
        for d in self._det.detect(np.ascontiguousarray(gray), True, params, tag_size_m):
            out.append(TagDetection(int(d.tag_id), np.asarray(d.corners, float) - 0.5, np.asarray(d.pose_R, float),
                                    np.asarray(d.pose_t, float).ravel(), float(d.decision_margin), float(d.pose_err)))
        return out

    def close(self) -> None:
        det = self._det
        if det is not None and det.tag_detector_ptr is not None:
            det.libc.apriltag_detector_destroy.restype = None
            det.libc.apriltag_detector_destroy(det.tag_detector_ptr)
            det.libc.tag36h11_destroy.restype = None
            for family in det.tag_families.values():
                det.libc.tag36h11_destroy(family)
            det.tag_detector_ptr = None
        self._det = None

    def __enter__(self) -> "TagDetector":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()
