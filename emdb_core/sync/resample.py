"""EM samples resampled to the phone's video frame times.

Positions are interpolated linearly, orientations by SLERP (scipy), both between the two EM samples
around each frame time. A frame whose bracketing samples are further apart than ``max_gap_s`` is
missing for that sensor (``valid`` false): gaps are never filled in. Quaternions of each sensor
are made sign-continuous over time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from emdb_core.geometry.rotations import continuous_quaternions, matrix_to_quat_wxyz
from emdb_core.io.em_log import EMLog


@dataclass
class SyncedEM:
    """EM-local sensor poses at video frames: ``p`` (T, S, 3) [m], ``R`` (T, S, 3, 3), ``q_wxyz``
    (T, S, 4) sign-continuous, ``valid`` (T, S); NaN where invalid. ``sensor_names`` (S,)."""

    frame_times_s: np.ndarray
    p: np.ndarray
    R: np.ndarray
    q_wxyz: np.ndarray
    valid: np.ndarray
    sensor_names: list[str]

    @property
    def missing_fraction(self) -> float:
        return float(1.0 - self.valid.mean())


def resample_to_frames(log: EMLog, clock_offset_s: float, frame_times_s: np.ndarray,
                       max_gap_s: float = 0.1) -> SyncedEM:
    """Resample ``log`` (EM clock) to ``frame_times_s`` (phone clock), EM = phone + offset."""
    T, S = len(frame_times_s), len(log.sensor_names)
    p = np.full((T, S, 3), np.nan)
    R = np.full((T, S, 3, 3), np.nan)
    valid = np.zeros((T, S), bool)
    t_em = frame_times_s + clock_offset_s
    for s in range(S):
        sel = log.sensor_id == s
        ts = log.timestamp_s[sel]
        if len(ts) < 2:
            continue
        k = np.searchsorted(ts, t_em, side="right") - 1
        ok = (k >= 0) & (k < len(ts) - 1)
        k = np.clip(k, 0, len(ts) - 2)
        ok &= (ts[k + 1] - ts[k]) <= max_gap_s
        w = np.clip((t_em - ts[k]) / (ts[k + 1] - ts[k]), 0.0, 1.0)
        ps = log.p[sel]
        p[ok, s] = (1 - w[ok, None]) * ps[k[ok]] + w[ok, None] * ps[k[ok] + 1]
        if ok.any():
            rot = Rotation.from_quat(log.q_wxyz[sel][:, [1, 2, 3, 0]])
            R[ok, s] = Slerp(ts, rot)(np.clip(t_em[ok], ts[0], ts[-1])).as_matrix()
        valid[:, s] = ok
    q = np.full((T, S, 4), np.nan)
    q[valid] = matrix_to_quat_wxyz(R[valid])
    q = continuous_quaternions(np.where(valid[..., None], q, 0.0))
    q[~valid] = np.nan
    return SyncedEM(frame_times_s, p, R, q, valid, list(log.sensor_names))
