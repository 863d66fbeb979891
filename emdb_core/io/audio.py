"""Phone audio as mono/stereo PCM WAV (scipy.io.wavfile)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import scipy.io.wavfile

from emdb_core.atomic import atomic_path
from emdb_core.io.errors import InputFileError


def write_wav(path: str | os.PathLike, samples: np.ndarray, rate_hz: int) -> None:
    """Write float samples in [-1, 1] as 16-bit PCM, atomically."""
    pcm = np.clip(np.round(np.asarray(samples) * 32767.0), -32768, 32767).astype(np.int16)
    with atomic_path(path) as tmp:
        scipy.io.wavfile.write(tmp, rate_hz, pcm)


def read_wav(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """Read a WAV file as mono float64 samples in [-1, 1] and its rate [Hz]."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "file not found")
    try:
        rate, data = scipy.io.wavfile.read(path)
    except Exception as exc:  # noqa: BLE001 - scipy's WAV parser fails in many ways on a bad file
        raise InputFileError(path, f"not a readable WAV file ({exc})") from None
    if data.size == 0 or rate <= 0:
        raise InputFileError(path, "empty audio or invalid sample rate")
    if np.issubdtype(data.dtype, np.integer):
        x = data.astype(np.float64) / float(np.iinfo(data.dtype).max)
    else:
        x = data.astype(np.float64)
    if x.ndim == 2:
        x = x.mean(axis=1)
    if not np.all(np.isfinite(x)):
        raise InputFileError(path, "NaN or infinite samples")
    return x, int(rate)
