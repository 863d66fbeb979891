"""Per-frame visibility of the person from the raw person masks: the release's ``good_frames_mask``
and bounding boxes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from emdb_core.ingest import layout
from emdb_core.io.images import read_mask

MIN_VISIBLE_FRACTION = 3e-4  # of the image area: 23 px at 320x240, 622 px at 1920x1080


def mask_visibility(mask_dir: Path, n_frames: int, shape: tuple[int, int],
                    min_visible_fraction: float = MIN_VISIBLE_FRACTION) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``good`` (T,) bool: at least ``min_visible_fraction`` of the image is the person (false when
    out of view or fully occluded); ``bboxes`` (T, 4) x_min, y_min, x_max, y_max [px] of the mask
    (zeros where empty); ``visible_px`` (T,) mask pixel counts. ``shape`` is (height, width)."""
    good = np.zeros(n_frames, bool)
    boxes = np.zeros((n_frames, 4))
    counts = np.zeros(n_frames, np.int64)
    threshold = max(1, int(round(min_visible_fraction * shape[0] * shape[1])))
    for i in range(n_frames):
        ys, xs = np.nonzero(read_mask(mask_dir / layout.mask_name(i), shape))
        counts[i] = len(xs)
        if len(xs):
            boxes[i] = [xs.min(), ys.min(), xs.max(), ys.max()]
        good[i] = len(xs) >= threshold
    return good, boxes, counts
