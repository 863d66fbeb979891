"""The images, person masks and cameras of the frames stage 3 fits, at the preset's scale.

Cameras are OpenCV with ``T_world_cam`` (T, 4, 4) the ARKit camera-to-world poses of the synced
phone stream; pixel centres at integer coordinates, so resizing by s maps u to (u + 0.5) s − 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from emdb_core.geometry.camera import gl_to_cv_pose, pixel_rays
from emdb_core.ingest import layout
from emdb_core.io.errors import InputFileError
from emdb_core.io.images import read_mask
from emdb_core.io.record3d import R3DReader


@dataclass
class Frames:
    """``rgb`` (T, H, W, 3) float in [0, 1], ``mask`` (T, H, W) bool, ``K`` (3, 3) at this scale,
    ``T_world_cam`` (T, 4, 4), ``frame_ids`` (T,) indices into the sequence."""

    rgb: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    frame_ids: np.ndarray
    _regions: dict[int, tuple[np.ndarray, tuple[int, int, int, int]]] = field(
        default_factory=dict, init=False, repr=False
    )

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) [px]."""
        return self.rgb.shape[2], self.rgb.shape[1]

    def rays(self, i: int, pixels: np.ndarray | None = None, device: str | torch.device = "cpu"
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """World origins and unit directions (N, 3) of frame ``i``'s ``pixels`` (N,) (row-major
        indices; default every pixel)."""
        W, H = self.size
        pixels = np.arange(W * H) if pixels is None else np.asarray(pixels)
        u, v = pixels % W, pixels // W
        d_world = pixel_rays(self.K, u, v) @ self.T_world_cam[i, :3, :3].T
        d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
        o = np.broadcast_to(self.T_world_cam[i, :3, 3], d_world.shape)
        def as_t(x):
            return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32, device=device)

        return as_t(o), as_t(d_world)

    def sample_pixels(self, i: int, n: int, person_fraction: float, rng: np.random.Generator) -> np.ndarray:
        """``n`` pixel indices of frame ``i``: ``person_fraction`` of them around the person — half
        in a band of 2 px about the mask's outline, half in the mask's box grown by 15 % and 4 px —
        and the rest uniform over the image."""
        W, H = self.size
        band, (x0, y0, x1, y1) = self._person_regions(i)
        n_person = int(round(n * person_fraction)) if x1 >= 0 else 0
        n_band = n_person // 2 if len(band) else 0
        box = rng.integers([x0, y0], [x1 + 1, y1 + 1], size=(n_person - n_band, 2))
        return np.concatenate([rng.choice(band, n_band) if n_band else np.zeros(0, np.int64), box[:, 1] * W + box[:, 0],
                               rng.integers(0, W * H, size=n - n_person)])

    def _person_regions(self, i: int) -> tuple[np.ndarray, tuple[int, int, int, int]]:
        """Frame ``i``'s outline band (pixel indices) and grown box (x0, y0, x1, y1; x1 = −1
        without a person), computed once per frame."""
        cache = self._regions
        if i not in cache:
            W, H = self.size
            mask = self.mask[i].astype(np.uint8)
            if not mask.any():
                cache[i] = np.zeros(0, np.int64), (0, 0, -1, -1)
                return cache[i]
            kernel = np.ones((5, 5), np.uint8)
            band = np.flatnonzero(cv2.dilate(mask, kernel) != cv2.erode(mask, kernel))
            ys, xs = np.nonzero(mask)
            gx, gy = 0.15 * np.ptp(xs) + 4, 0.15 * np.ptp(ys) + 4
            cache[i] = band, (int(max(xs.min() - gx, 0)), int(max(ys.min() - gy, 0)), int(min(xs.max() + gx, W - 1)),
                              int(min(ys.max() + gy, H - 1)))
        return cache[i]


def scaled_intrinsics(K: np.ndarray, scale: float) -> np.ndarray:
    """Intrinsics of an image resized by ``scale`` (pixel centres at integers)."""
    out = K.astype(np.float64).copy()
    out[:2, :2] *= scale
    out[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
    return out


def load_frames(seq_dir: Path, start: int, stop: int, max_width: int = 0) -> Frames:
    """Frames [start, stop) of the raw sequence ``seq_dir`` (``phone.r3d`` and ``masks/``), shrunk
    to at most ``max_width`` pixels wide (0: as recorded)."""
    r3d = R3DReader(seq_dir / layout.PHONE_R3D)
    if not 0 <= start < stop <= r3d.n_frames:
        raise InputFileError(seq_dir / layout.PHONE_R3D, f"frames [{start}, {stop}) requested, {r3d.n_frames} recorded")
    W, H = r3d.meta.width, r3d.meta.height
    scale = min(max_width / W, 1.0) if max_width else 1.0
    size = (max(int(round(W * scale)), 8), max(int(round(H * scale)), 8))
    rgb, mask = [], []
    for i in range(start, stop):
        rgb.append(cv2.resize(r3d.rgb(i), size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255)
        m = read_mask(seq_dir / layout.MASKS_DIR / layout.mask_name(i), (H, W)).astype(np.float32)
        mask.append(cv2.resize(m, size, interpolation=cv2.INTER_AREA) >= 0.5)
    T_world_cam = gl_to_cv_pose(r3d.meta.T_world_cam_gl)[start:stop]
    return Frames(np.stack(rgb), np.stack(mask), scaled_intrinsics(r3d.meta.K, size[0] / W), T_world_cam,
                  np.arange(start, stop))
