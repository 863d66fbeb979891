"""Small line plots rendered with OpenCV (PNG bytes), for materialisation metadata."""

from __future__ import annotations

import cv2
import numpy as np


def line_plot_png(series: list[tuple[np.ndarray, np.ndarray, tuple[int, int, int], str]], title: str,
                  x_label: str, width: int = 640, height: int = 240) -> bytes:
    """Plot (x, y, BGR colour, label) series, each y scaled to [0, 1], on a shared x axis."""
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 40, 10, 28, 30
    xs = np.concatenate([s[0] for s in series])
    x0, x1 = float(xs.min()), float(xs.max())
    span = max(x1 - x0, 1e-12)
    to_px = lambda x, y: np.stack([left + (x - x0) / span * (width - left - right),  # noqa: E731
                                   height - bottom - y * (height - top - bottom)], axis=1).astype(np.int32)
    cv2.rectangle(img, (left, top), (width - right, height - bottom), (180, 180, 180), 1)
    for k, (x, y, colour, label) in enumerate(series):
        y = np.asarray(y, float)
        y = (y - y.min()) / max(float(np.ptp(y)), 1e-12)
        cv2.polylines(img, [to_px(np.asarray(x, float), y)], False, colour, 1, cv2.LINE_AA)
        cv2.putText(img, label, (left + 8 + 200 * k, top - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    for frac in (0.0, 0.5, 1.0):
        xv = x0 + frac * span
        px = int(left + frac * (width - left - right))
        cv2.putText(img, f"{xv:.2f}", (max(px - 15, 0), height - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1)
    cv2.putText(img, f"{title}  [{x_label}]", (width // 2 - 120, height - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (0, 0, 0), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    return buf.tobytes()
