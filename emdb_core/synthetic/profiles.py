"""Noise profiles of the capture simulator. ``paper`` follows the paper's hardware figures;
``clean`` switches every corruption off. Every field can be overridden."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace


@dataclass(frozen=True)
class NoiseProfile:
    em_pos_sigma_m: float = 0.01 / 3 ** 0.5  # 1 cm RMS position error (per-axis sigma)
    em_rot_sigma_deg: float = 2.5
    em_slip_m: float = 0.005  # slow skin slip over a sequence
    em_slip_deg: float = 2.0
    em_loss_enter: float = 0.004  # Gilbert-Elliott burst loss: good->bad per sample
    em_loss_leave: float = 0.25  # bad->good per sample
    em_rate_hz: float = 60.0
    em_random_phase: bool = True  # EM samples fall anywhere between video frames
    arkit_pos_sigma_m: float = 0.02
    arkit_rot_sigma_deg: float = 0.6
    arkit_drift_m_per_s: float = 0.003
    depth_rel_sigma: float = 0.01
    depth_hole_fraction: float = 0.03
    kp_pixel_sigma: float = 2.0
    kp_outlier_rate: float = 0.02
    kp_miss_rate: float = 0.03
    second_person_rate: float = 0.1
    audio_noise: float = 0.02
    registration_sigma_deg: float = 0.5
    scan_noise_m: float = 0.002

    def override(self, **kwargs: float) -> "NoiseProfile":
        known = {f.name for f in fields(self)}
        bad = set(kwargs) - known
        if bad:
            raise ValueError(f"unknown noise parameters {sorted(bad)}")
        return replace(self, **kwargs)


PROFILES = {
    "paper": NoiseProfile(),
    "clean": NoiseProfile(em_random_phase=False, em_pos_sigma_m=0.0, em_rot_sigma_deg=0.0, em_slip_m=0.0, em_slip_deg=0.0,
                          em_loss_enter=0.0, arkit_pos_sigma_m=0.0, arkit_rot_sigma_deg=0.0, arkit_drift_m_per_s=0.0,
                          depth_rel_sigma=0.0, depth_hole_fraction=0.0, kp_pixel_sigma=0.0, kp_outlier_rate=0.0,
                          kp_miss_rate=0.0, second_person_rate=0.0, audio_noise=0.0, registration_sigma_deg=0.0,
                          scan_noise_m=0.0),
}
