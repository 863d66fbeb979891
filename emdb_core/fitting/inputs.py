"""What stages 1 and 2 read for one sequence: the synced EM and keypoints, the subject's shape and
skin-to-sensor offsets, the phone's cameras and the person's depth points in the world frame.

World = the phone's ARKit frame (y up); cameras are OpenCV (x right, y down, z forward);
``T_cam_world`` (T, 4, 4) maps world points into the camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from emdb_core.calibration.shape import SubjectShape
from emdb_core.calibration.skin_offsets import SkinOffsets
from emdb_core.geometry.camera import gl_to_cv_pose, invert_rigid, transform, unproject
from emdb_core.ingest import layout
from emdb_core.io.artefacts import read_artefact
from emdb_core.io.errors import InputFileError
from emdb_core.io.images import read_mask
from emdb_core.io.record3d import R3DReader
from emdb_core.sync.streams import SyncedStreams

DEPTH_POINTS = 120  # masked depth points per frame for E_pcl (400 fitted no better on the bench, at 3x the cost)


@dataclass
class SequenceInputs:
    """Per-frame inputs of one sequence (T frames, S sensors, N points at most per frame).

    ``p_em`` (T, S, 3) [m] and ``R_em`` (T, S, 3, 3) EM-local sensor poses, ``valid`` (T, S);
    ``v_offset`` (S, 3) [m], ``Q_offset`` (S, 3, 3) skin-to-sensor offsets; ``betas`` (10,);
    ``keypoints`` (T, 25, 3) OpenPose (x, y [px], confidence); ``K`` (3, 3); ``T_cam_world``
    (T, 4, 4); ``points_world`` (T, N, 3) [m] masked depth points, the first ``n_points[t]`` valid;
    ``image_size`` (width, height) [px]."""

    name: str
    gender: str
    betas: np.ndarray
    p_em: np.ndarray
    R_em: np.ndarray
    valid: np.ndarray
    v_offset: np.ndarray
    Q_offset: np.ndarray
    keypoints: np.ndarray
    K: np.ndarray
    T_cam_world: np.ndarray
    points_world: np.ndarray
    n_points: np.ndarray
    image_size: tuple[int, int]

    @property
    def n_frames(self) -> int:
        return len(self.p_em)

    def take(self, frames: slice | np.ndarray) -> SequenceInputs:
        """The ``frames`` (a slice or frame indices) as their own inputs."""
        per_frame = ("p_em", "R_em", "valid", "keypoints", "T_cam_world", "points_world", "n_points")
        kw = {f: getattr(self, f)[frames] if f in per_frame else getattr(self, f)
              for f in self.__dataclass_fields__}
        return SequenceInputs(**kw)


def evenly_spread(u: np.ndarray, v: np.ndarray, n: int) -> np.ndarray:
    """Indices of at most ``n`` of the pixels (u, v) (M,) spread evenly over them: those on the
    coarsest pixel grid that still holds ``n``, thinned evenly in raster order."""
    if len(u) <= n:
        return np.arange(len(u))
    step = int(np.sqrt(len(u) / n))
    while step > 1 and np.count_nonzero((u % step == 0) & (v % step == 0)) < n:
        step -= 1
    on_grid = np.nonzero((u % step == 0) & (v % step == 0))[0]
    return on_grid[np.round(np.linspace(0, len(on_grid) - 1, n)).astype(int)]


def masked_points(depth_m: np.ndarray, confidence: np.ndarray, mask: np.ndarray, K: np.ndarray,
                  T_world_cam: np.ndarray, image_size: tuple[int, int], max_points: int | None = None) -> np.ndarray:
    """World points (M, 3) of the depth pixels (dh, dw) fully inside the person ``mask`` (H, W)
    with high confidence (2), at most ``max_points`` spread evenly over the person
    (:func:`evenly_spread`). Depth intrinsics are the RGB ``K`` scaled to the depth resolution."""
    dh, dw = depth_m.shape
    W, H = image_size
    inside = cv2.resize(mask.astype(np.float32), (dw, dh), interpolation=cv2.INTER_AREA) >= 0.999
    ok = inside & (confidence == 2) & (depth_m > 0)
    v, u = np.nonzero(ok)
    if max_points is not None:
        keep = evenly_spread(u, v, max_points)
        u, v = u[keep], v[keep]
    z = depth_m[v, u].astype(np.float64)
    x_full = (u + 0.5) * W / dw - 0.5
    y_full = (v + 0.5) * H / dh - 0.5
    return transform(T_world_cam, unproject(K, x_full, y_full, z))


def phone_point_clouds(seq_dir: Path, max_points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, R3DReader]:
    """Masked depth points of every frame, at most ``max_points`` each, spread evenly over the
    person (0 reads no depth, for stage 1):
    points (T, N, 3) [m, world], counts (T,), ``T_world_cam`` (T, 4, 4) OpenCV, and the reader."""
    r3d = R3DReader(seq_dir / layout.PHONE_R3D)
    T_world_cam = gl_to_cv_pose(r3d.meta.T_world_cam_gl)
    size = (r3d.meta.width, r3d.meta.height)
    pts = np.zeros((r3d.n_frames, max_points, 3))
    counts = np.zeros(r3d.n_frames, dtype=np.int64)
    for i in range(r3d.n_frames if max_points > 0 else 0):
        mask = read_mask(seq_dir / layout.MASKS_DIR / layout.mask_name(i), (r3d.meta.height, r3d.meta.width))
        p = masked_points(r3d.depth(i), r3d.confidence(i), mask, r3d.meta.K, T_world_cam[i], size, max_points)
        pts[i, : len(p)] = p
        counts[i] = len(p)
    return pts, counts, T_world_cam, r3d


def sequence_inputs(seq_dir: Path, synced: SyncedStreams, shape: SubjectShape, offsets: SkinOffsets,
                    max_points: int = DEPTH_POINTS, offsets_source: str = "skin_to_sensor_offsets") -> SequenceInputs:
    """Assemble the inputs from the raw sequence folder and the sync, shape and offsets artefacts
    (``offsets_source`` names the offsets in errors)."""
    if synced.em.sensor_names != offsets.sensor_names:
        raise InputFileError(offsets_source, f"sensors {offsets.sensor_names} differ from the EM log's "
                                             f"{synced.em.sensor_names}", "sensor_names")
    pts, counts, T_world_cam, r3d = phone_point_clouds(seq_dir, max_points)
    T = len(synced.em.p)
    if r3d.n_frames != T:
        raise InputFileError(seq_dir / layout.PHONE_R3D, f"{r3d.n_frames} frames, synced streams have {T}")
    valid = synced.em.valid
    return SequenceInputs(
        name=f"{seq_dir.parent.name}_{seq_dir.name}",
        gender=shape.gender,
        betas=shape.betas,
        p_em=np.where(valid[..., None], synced.em.p, 0.0),
        R_em=np.where(valid[..., None, None], synced.em.R, 0.0),
        valid=valid,
        v_offset=offsets.v,
        Q_offset=offsets.Q,
        keypoints=synced.keypoints_2d,
        K=r3d.meta.K,
        T_cam_world=invert_rigid(T_world_cam),
        points_world=pts,
        n_points=counts,
        image_size=(r3d.meta.width, r3d.meta.height),
    )


def load_sequence_inputs(seq_dir: Path, synced_npz: Path, shape_npz: Path, offsets_npz: Path,
                         max_points: int = DEPTH_POINTS) -> SequenceInputs:
    """:func:`sequence_inputs` from the artefact files (for scripts outside Dagster)."""
    return sequence_inputs(seq_dir, read_artefact(synced_npz, SyncedStreams), read_artefact(shape_npz, SubjectShape),
                           read_artefact(offsets_npz, SkinOffsets), max_points, str(offsets_npz))
