"""Hand-clap detection in the phone audio and in the EM wrist accelerations, below one sample.

Audio: the onset of the short-time energy envelope (1 ms window), located where the envelope first
crosses half of its peak, interpolated between samples. EM: a clap is a velocity reversal (a kink
in position, a spike in acceleration) of both wrists, located by a kink-fitting matched filter.
The EM->phone clock offset is ``t_em - t_phone`` of the clap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emdb_core.io.em_log import EMLog


class ClapNotFoundError(ValueError):
    """No clap stands out of the background in the search window (message says where)."""


@dataclass
class ClapDetection:
    """``time_s`` of the clap on the stream's own clock, ``snr`` (peak over robust noise level) and
    the detection signal for plots: ``signal_t`` (N,) [s] and ``signal`` (N,)."""

    time_s: float
    snr: float
    signal_t: np.ndarray
    signal: np.ndarray


def _robust_sigma(x: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(x - np.median(x))) + 1e-12)


def audio_clap(samples: np.ndarray, rate_hz: int, window_s: tuple[float, float] = (0.0, 6.0),
               min_snr: float = 8.0, source: str = "audio") -> ClapDetection:
    """Clap onset [s] in mono ``samples`` within ``window_s`` (seconds from the first sample)."""
    lo, hi = (int(max(0, w * rate_hz)) for w in window_s)
    x = np.asarray(samples, dtype=np.float64)[lo:hi]
    if len(x) < rate_hz // 10:
        raise ClapNotFoundError(f"{source}: the clap window {window_s} s holds too little audio")
    win = max(1, rate_hz // 1000)
    env = np.sqrt(np.convolve(x * x, np.ones(win) / win, mode="same"))
    peak = int(np.argmax(env))
    snr = (env[peak] - np.median(env)) / _robust_sigma(env)
    if snr < min_snr:
        raise ClapNotFoundError(f"{source}: no clap in {window_s} s (peak/noise {snr:.1f} < {min_snr})")
    half = 0.5 * env[peak]
    k = peak
    while k > 0 and env[k - 1] >= half:
        k -= 1
    frac = 0.0 if k == 0 else (half - env[k - 1]) / max(env[k] - env[k - 1], 1e-12)
    onset = (lo + k - 1 + frac) / rate_hz
    return ClapDetection(float(onset), float(snr), (lo + np.arange(len(env))) / rate_hz, env)


def em_rate_hz(log: EMLog) -> float:
    """Nominal EM sample rate from the median timestamp step of the first sensor."""
    t = log.timestamp_s[log.sensor_id == log.sensor_id[0]]
    return float(1.0 / np.median(np.diff(t)))


def _kink_fit(t: np.ndarray, p: np.ndarray, tau: float, centre: float, half_window_s: float,
              degree: int) -> tuple[float, float, int]:
    """Least-squares fits of the positions (n, 3) within ``half_window_s`` of ``centre``: one
    polynomial of ``degree`` (1 or 2), and two meeting continuously (any slopes) at ``tau``.
    Returns (SSE of the single polynomial, SSE of the kinked fit, samples used)."""
    sel = (np.abs(t - centre) <= half_window_s) & np.isfinite(p[:, 0])
    if sel.sum() < 8:
        return 0.0, 0.0, 0
    d = t[sel] - tau
    y = p[sel]
    lo, hi = np.minimum(d, 0.0), np.maximum(d, 0.0)
    smooth = np.stack([np.ones_like(d), d, d * d][: degree + 1], axis=1)
    kink = np.stack([np.ones_like(d), lo, hi, lo * lo, hi * hi][: 2 * degree + 1], axis=1)
    sse = []
    for A in (smooth, kink):
        coef = np.linalg.lstsq(A, y, rcond=None)[0]
        sse.append(float(((y - A @ coef) ** 2).sum()))
    return sse[0], sse[1], int(sel.sum())


def em_clap(log: EMLog, wrists: tuple[str, str] = ("left_wrist", "right_wrist"), window_s: float = 3.0,
            half_window_s: float = 0.15, min_snr: float = 8.0) -> ClapDetection:
    """Clap time [s, EM clock] in the first ``window_s`` seconds of the recording (the capture
    protocol claps right after the T-pose, before any activity).

    A clap is a velocity reversal of both wrists (a kink in position). Search: at every candidate
    time (1/8-sample steps) the wrists' positions within ``half_window_s`` are fitted by one line
    and by two lines meeting there; the largest reduction of squared error marks the clap (a
    matched filter, robust to EM noise that swamps raw second differences). Refinement: with the
    window held fixed around that time, the meeting time of two parabolas (curved approach and
    rebound) that minimises the squared error, in 1/32-sample steps. ``snr`` is the square root of
    the refined fit's error reduction over its residual variance."""
    dt = 1.0 / em_rate_hz(log)
    tracks = []
    for w in wrists:
        if w not in log.sensor_names:
            raise ValueError(f"sensor '{w}' is not in the EM log (has {log.sensor_names})")
        sel = log.sensor_id == log.sensor_names.index(w)
        if sel.sum() < 10:
            raise ClapNotFoundError(f"EM: sensor '{w}' has only {int(sel.sum())} samples")
        tracks.append((log.timestamp_s[sel], log.p[sel]))

    def fits(tau: float, centre: float, degree: int) -> list[tuple[float, float, int]]:
        return [_kink_fit(t, p, tau, centre, half_window_s, degree) for t, p in tracks]

    t0 = max(t[0] for t, _ in tracks) + half_window_s
    taus = np.arange(t0, t0 + window_s - 2 * half_window_s, dt / 8)
    gain = np.array([sum(a - b for a, b, _ in fits(tau, tau, 1)) for tau in taus])
    coarse = float(taus[int(np.argmax(gain))])
    fine = coarse + np.arange(-2 * dt, 2 * dt, dt / 32)
    sse = np.array([sum(b for _, b, _ in fits(tau, coarse, 2)) for tau in fine])
    best = float(fine[int(np.argmin(sse))])
    final = fits(best, coarse, 2)
    dof = sum(3 * (n - 5) for _, _, n in final)
    noise_var = sum(b for _, b, _ in final) / max(dof, 1)
    snr = float(np.sqrt(max(sum(a - b for a, b, _ in final), 0.0) / max(noise_var, 1e-12)))
    if snr < min_snr:
        raise ClapNotFoundError(f"EM: no clap in the first {window_s} s of {wrists} (kink/noise {snr:.1f} < {min_snr})")
    return ClapDetection(best, snr, taus, gain)


@dataclass
class ClockSync:
    """``offset_s``: EM clock minus phone clock; detections of both streams."""

    offset_s: float
    audio: ClapDetection
    em: ClapDetection

    @property
    def confidence(self) -> float:
        """The weaker of the two detections' peak/noise ratios."""
        return min(self.audio.snr, self.em.snr)


def clock_offset(audio: np.ndarray, rate_hz: int, log: EMLog, audio_name: str = "audio") -> ClockSync:
    """EM->phone clock offset from the clap seen in both streams."""
    a = audio_clap(audio, rate_hz, source=audio_name)
    e = em_clap(log)
    return ClockSync(e.time_s - a.time_s, a, e)
