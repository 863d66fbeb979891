"""Apriltag 36h11 detection in one calibrated image (pupil-apriltags), in OpenCV conventions.

AprilTag puts pixel centres at +0.5 (OpenCV at 0): detected corners are shifted by -0.5. The tag
frame is AprilTag's (x right, y down seen from the front, z into the tag); the detector returns
the corners of the black square in the order of :func:`tag_corners`. Single-view poses come from
OpenCV's planar-square PnP (IPPE), which yields both solutions of the mirror ambiguity.

pupil-apriltags' own finaliser frees the tag family before the detector that still refers to it,
which aborts the process now and then when the garbage collector runs it; :class:`TagDetector`
tears both down in the right order, deterministically (use it as a context manager).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pupil_apriltags import Detector

from emdb_core.geometry.rotations import aa_to_matrix

FAMILY = "tag36h11"


def tag_corners(size_m: float) -> np.ndarray:
    """The black square's corners (4, 3) in the tag frame, in the detector's corner order."""
    h = size_m / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass
class TagDetection:
    """One tag in one image: ``corners_px`` (4, 2) OpenCV pixels in :func:`tag_corners` order,
    detector ``margin``; ``poses`` the IPPE solutions (R_cam_tag (3, 3), t_cam_tag (3,)), best
    reprojection first."""

    tag_id: int
    corners_px: np.ndarray
    margin: float
    poses: list[tuple[np.ndarray, np.ndarray]]


def square_poses(corners_px: np.ndarray, K: np.ndarray, size_m: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Both IPPE solutions (R_cam_tag, t_cam_tag) of a square tag, best reprojection first."""
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(tag_corners(size_m), corners_px, K, None,
                                                flags=cv2.SOLVEPNP_IPPE_SQUARE)
    order = np.argsort(np.asarray(errs).ravel()[:n])
    return [(aa_to_matrix(rvecs[i].ravel()), tvecs[i].ravel()) for i in order]


class TagDetector:
    """Detects 36h11 tags; ``quad_decimate`` > 1 finds quads on a decimated image (faster; the
    edges are still refined at full resolution)."""

    def __init__(self, quad_decimate: float = 2.0, nthreads: int = 2) -> None:
        self._det = Detector(families=FAMILY, nthreads=nthreads, quad_decimate=quad_decimate, refine_edges=1)

    def detect(self, gray: np.ndarray, K: np.ndarray, tag_size_m: float) -> list[TagDetection]:
        """Tags in a uint8 grayscale image seen through OpenCV intrinsics ``K``."""
        out = []
        for d in self._det.detect(np.ascontiguousarray(gray)):
            corners = np.asarray(d.corners, float) - 0.5
            out.append(TagDetection(int(d.tag_id), corners, float(d.decision_margin),
                                    square_poses(corners, K, tag_size_m)))
        return out

    def close(self) -> None:
        det = getattr(self, "_det", None)  # None when __init__ failed
        if det is not None and det.tag_detector_ptr is not None:
            det.libc.apriltag_detector_destroy.restype = None
            det.libc.apriltag_detector_destroy(det.tag_detector_ptr)
            det.libc.tag36h11_destroy.restype = None
            for family in det.tag_families.values():
                det.libc.tag36h11_destroy(family)
            det.tag_detector_ptr = None
        self._det = None

    def __enter__(self) -> TagDetector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()
