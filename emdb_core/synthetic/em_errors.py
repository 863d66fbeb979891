"""How the simulated EM tracker errs, in the source's frame (EM-local), per sample.

A measured sensor pose is the true pose relative to the source corrupted by, in order:

1. **Field distortion** (metal and electronics near the source and sensors bend its field): a static
   smooth field of position ``Δp(p)`` and orientation ``ΔR(p) = exp(ω(p))`` over the sensor's true
   position ``p`` in the source frame (:class:`~emdb_core.synthetic.smooth_field.SmoothField`,
   length scale ``em_distortion_length_m``), drawn once per recording: the studio, each
   in-the-wild location and the rig recording each bend the field their own way. Its RMS over
   space is ``em_distortion_m`` / ``em_distortion_deg``: most of the hardware's 1 cm / 2–3°.
2. **Per-sensor bias**: a constant offset of each physical sensor (its coil's calibration), drawn once
   per capture (:class:`EMHardware`) and the same in every recording, RMS ``em_bias_m`` / ``em_bias_deg``.
3. **Measurement noise that grows with range**. A dipole field falls off as r⁻³, so the signal-to-
   noise ratio does too; a position resolved from it errs ∝ r · r³ = r⁴ and an orientation ∝ r³.
   RMS position noise ``σ_p(r) = em_range_sigma_m · (r / em_range_ref_m)⁴`` and RMS orientation
   noise ``σ_θ(r) = em_range_sigma_deg · (r / em_range_ref_m)³`` at range ``r = |p|``. Trackers
   low-pass their output; ``em_filter_hz`` > 0 applies a causal 2nd-order Butterworth filter at that
   cut-off, normalised so that σ stays the RMS of the output.
4. **White noise** of constant size, ``em_pos_sigma_m`` (per axis) and ``em_rot_sigma_deg``: the old
   model, used alone by the ``white`` profile.

Skin slip (the sensor moves on the body) and packet loss are applied elsewhere (``em_stream``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, lfilter

from emdb_core.geometry.rotations import aa_to_matrix
from emdb_core.synthetic.profiles import NoiseProfile
from emdb_core.synthetic.smooth_field import SmoothField

MAX_SENSORS = 16


@dataclass(frozen=True)
class EMHardware:
    """Per-sensor constant biases of one set of physical sensors: position ``bias_p`` (N, 3) [m] and
    rotation vector ``bias_r`` (N, 3) [rad], for sensor indices 0..N-1."""

    bias_p: np.ndarray
    bias_r: np.ndarray

    @classmethod
    def draw(cls, noise: NoiseProfile, rng: np.random.Generator, n: int = MAX_SENSORS) -> EMHardware:
        return cls(rng.normal(0, noise.em_bias_m / np.sqrt(3), (n, 3)),
                   rng.normal(0, np.radians(noise.em_bias_deg) / np.sqrt(3), (n, 3)))


def range_sigmas(noise: NoiseProfile, r_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RMS position [m] and orientation [rad] noise at ranges ``r_m`` from the source (the r⁴ / r³ law)."""
    u = np.asarray(r_m) / noise.em_range_ref_m
    return noise.em_range_sigma_m * u ** 4, np.radians(noise.em_range_sigma_deg) * u ** 3


def _coloured(rng: np.random.Generator, shape: tuple[int, ...], noise: NoiseProfile, rate_hz: float) -> np.ndarray:
    """Unit-RMS noise (T, ...) per axis, low-passed along time when ``em_filter_hz`` is set."""
    x = rng.normal(0.0, 1.0, shape)
    if noise.em_filter_hz <= 0 or noise.em_filter_hz >= rate_hz / 2:
        return x
    b, a = butter(2, noise.em_filter_hz / (rate_hz / 2))
    impulse = lfilter(b, a, np.r_[1.0, np.zeros(4095)])
    return lfilter(b, a, x, axis=0) / np.sqrt((impulse ** 2).sum())


def corrupt(p_loc: np.ndarray, R_loc: np.ndarray, rate_hz: float, noise: NoiseProfile, hardware: EMHardware,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Measured positions (T, S, 3) [m] and rotations (T, S, 3, 3) from the true source-frame poses
    ``p_loc``, ``R_loc`` of S sensors sampled at ``rate_hz``; draws this recording's distortion."""
    T, S = p_loc.shape[:2]
    if S > len(hardware.bias_p):
        raise ValueError(f"{S} sensors, but the hardware model has {len(hardware.bias_p)}")
    length = noise.em_distortion_length_m
    dist_p = SmoothField.draw(rng, 3, 3, length, noise.em_distortion_m / np.sqrt(3))
    dist_r = SmoothField.draw(rng, 3, 3, length, np.radians(noise.em_distortion_deg) / np.sqrt(3))
    sig_p, sig_r = range_sigmas(noise, np.linalg.norm(p_loc, axis=-1))
    n_p = _coloured(rng, (T, S, 3), noise, rate_hz) * sig_p[..., None] / np.sqrt(3)
    n_r = _coloured(rng, (T, S, 3), noise, rate_hz) * sig_r[..., None] / np.sqrt(3)
    white_p = rng.normal(0, noise.em_pos_sigma_m, (T, S, 3))
    white_r = rng.normal(0, np.radians(noise.em_rot_sigma_deg) / np.sqrt(3), (T, S, 3))
    p = p_loc + dist_p(p_loc) + hardware.bias_p[:S] + n_p + white_p
    R = aa_to_matrix(white_r) @ aa_to_matrix(n_r) @ aa_to_matrix(np.broadcast_to(hardware.bias_r[:S], (T, S, 3))) \
        @ aa_to_matrix(dist_r(p_loc)) @ R_loc
    return p, R
