"""Image files (person masks, studio camera frames) via OpenCV, with validation."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from emdb_core.atomic import atomic_write_bytes
from emdb_core.io.errors import InputFileError


def encode_image(image: np.ndarray, suffix: str = ".png", jpeg_quality: int = 92) -> bytes:
    """The bytes of a grayscale (H, W) or RGB (H, W, 3) uint8 image as ``suffix`` (.png or .jpg)."""
    img = image[..., ::-1] if image.ndim == 3 else image
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if suffix == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buf = cv2.imencode(suffix, np.ascontiguousarray(img), params)
    if not ok:
        raise ValueError(f"cannot encode a {image.shape} {image.dtype} image as {suffix}")
    return buf.tobytes()


def write_image(path: str | os.PathLike, image: np.ndarray, jpeg_quality: int = 92) -> None:
    """Write a grayscale (H, W) or RGB (H, W, 3) uint8 image (.png or .jpg), atomically."""
    path = Path(path)
    atomic_write_bytes(path, encode_image(image, path.suffix, jpeg_quality))


def read_image(path: str | os.PathLike, gray: bool = False) -> np.ndarray:
    """Read an image as uint8 RGB (H, W, 3) or grayscale (H, W)."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "file not found")
    data = np.fromfile(path, np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise InputFileError(path, "not a decodable image (corrupt or truncated)")
    return img if gray else img[..., ::-1]


def read_mask(path: str | os.PathLike, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a person mask PNG as bool (H, W) (foreground = value > 127)."""
    m = read_image(path, gray=True)
    if shape is not None and m.shape != tuple(shape):
        raise InputFileError(path, f"mask is {m.shape}, expected {tuple(shape)}")
    return m > 127
