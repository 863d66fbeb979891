"""Small line plots rendered with OpenCV (PNG bytes), for materialisation metadata."""

from __future__ import annotations

import cv2
import numpy as np


def line_plot_png(series: list[tuple[np.ndarray, np.ndarray, tuple[int, int, int], str]], title: str,
                  x_label: str, width: int = 640, height: int = 240, shared_y: bool = False) -> bytes:
    """Plot (x, y, BGR colour, label) series on a shared x axis; each y scaled to its own range, or
    with ``shared_y`` all on one y axis whose range is printed."""
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 40, 10, 28, 30
    xs = np.concatenate([s[0] for s in series])
    x0, x1 = float(xs.min()), float(xs.max())
    span = max(x1 - x0, 1e-12)
    to_px = lambda x, y: np.stack([left + (x - x0) / span * (width - left - right),  # noqa: E731
                                   height - bottom - y * (height - top - bottom)], axis=1).astype(np.int32)
    cv2.rectangle(img, (left, top), (width - right, height - bottom), (180, 180, 180), 1)
    ys = np.concatenate([np.asarray(s[1], float) for s in series])
    y_lo, y_hi = float(ys.min()), float(ys.max())
    for k, (x, y, colour, label) in enumerate(series):
        y = np.asarray(y, float)
        lo, span_y = (y_lo, y_hi - y_lo) if shared_y else (float(y.min()), float(np.ptp(y)))
        y = (y - lo) / max(span_y, 1e-12)
        cv2.polylines(img, [to_px(np.asarray(x, float), y)], False, colour, 1, cv2.LINE_AA)
        step = (width - left - right) // max(len(series), 1)
        cv2.putText(img, label, (left + 4 + step * k, top - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4 if len(series) < 4 else 0.33,
                    colour, 1, cv2.LINE_AA)
    for frac in (0.0, 0.5, 1.0):
        xv = x0 + frac * span
        px = int(left + frac * (width - left - right))
        cv2.putText(img, f"{xv:.2f}", (max(px - 15, 0), height - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1)
    if shared_y:
        cv2.putText(img, f"{y_hi:.3g}", (2, top + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1)
        cv2.putText(img, f"{y_lo:.3g}", (2, height - bottom), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1)
    cv2.putText(img, f"{title}  [{x_label}]", (width // 2 - 120, height - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (0, 0, 0), 1, cv2.LINE_AA)
    return _png(img)


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    return buf.tobytes()


def histogram_png(values: np.ndarray, bins: int, title: str, x_label: str, width: int = 480, height: int = 240) -> bytes:
    """Histogram of ``values`` as bars with counts on top."""
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 30, 10, 28, 34
    counts, edges = np.histogram(values, bins=bins)
    bw = (width - left - right) / max(len(counts), 1)
    peak = max(int(counts.max()) if len(counts) else 1, 1)
    for k, c in enumerate(counts):
        x0, x1 = int(left + k * bw + 2), int(left + (k + 1) * bw - 2)
        y0 = int(height - bottom - c / peak * (height - top - bottom))
        cv2.rectangle(img, (x0, y0), (x1, height - bottom), (200, 120, 40), -1)
        cv2.putText(img, str(int(c)), (x0, y0 - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"{edges[k]:.0f}", (x0, height - bottom + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1)
    cv2.putText(img, f"{title}  [{x_label}]", (left, height - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return _png(img)


def top_down_png(paths: list[tuple[np.ndarray, tuple[int, int, int], str]], title: str, size: int = 360) -> bytes:
    """Top-down view (x right, z down the image) of (T, 2) ground-plane trajectories [m], on one
    equal-aspect scale; each path starts with a dot."""
    img = np.full((size, size, 3), 255, np.uint8)
    margin = 30
    pts = np.concatenate([p for p, _, _ in paths])
    lo, hi = pts.min(0), pts.max(0)
    scale = (size - 2 * margin) / max(float((hi - lo).max()), 1e-6)
    centre = (lo + hi) / 2
    to_px = lambda p: ((p - centre) * scale + size / 2).astype(np.int32)  # noqa: E731
    for k, (p, colour, label) in enumerate(paths):
        px = to_px(np.asarray(p, float))
        cv2.polylines(img, [px], False, colour, 1, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in px[0]), 3, colour, -1)
        cv2.putText(img, label, (8, 16 + 14 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    cv2.putText(img, f"{title}  (1 m = {scale:.0f} px)", (8, size - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1,
                cv2.LINE_AA)
    return _png(img)
