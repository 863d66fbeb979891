"""Noise profiles of the capture simulator. ``paper`` follows the paper's hardware figures with
physically grounded EM errors (:mod:`emdb_core.synthetic.em_errors`), a person the body model cannot
represent exactly (:mod:`emdb_core.synthetic.person`) and a detector-like 2D keypoint error;
``white`` is the older EM model (white noise per sample, 1 cm / 2.5°) with everything else as
``paper``; ``clean`` switches every corruption off. Every field can be overridden."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace


@dataclass(frozen=True)
class NoiseProfile:
    em_pos_sigma_m: float = 0.0  # white noise per axis (the ``white`` profile: 1 cm RMS)
    em_rot_sigma_deg: float = 0.0  # white noise angle RMS (``white``: 2.5)
    em_distortion_m: float = 0.009  # RMS of the static field distortion (position), over space
    em_distortion_deg: float = 2.3  # RMS of the static field distortion (orientation)
    em_distortion_length_m: float = 0.3  # its correlation length
    em_bias_m: float = 0.003  # RMS per-sensor constant bias
    em_bias_deg: float = 0.8
    em_range_ref_m: float = 0.5  # range at which the range noise law's constants hold
    em_range_sigma_m: float = 0.0003  # RMS position noise at the reference range (grows as r^4)
    em_range_sigma_deg: float = 0.05  # RMS orientation noise there (grows as r^3)
    em_filter_hz: float = 0.0  # the tracker's output low-pass (0: none)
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
    kp_pixel_sigma: float = 2.0  # studio scan keypoints [px]
    kp_size_sigma: float = 0.01  # phone keypoint noise, fraction of the person's height in the image
    kp_offset_scale: float = 1.0  # scales the detector's systematic keypoint offsets (person.KEYPOINT_OFFSETS)
    kp_offset_sigma_m: float = 0.005  # per-subject variation of those offsets, per axis
    kp_swap_rate: float = 0.01  # per frame: the detector swaps the left and right arm or leg
    body_surface_m: float = 0.012  # RMS person-specific surface offset along the normal
    body_surface_length_m: float = 0.12
    cloth_m: float = 0.02  # mean thickness of loose clothing (shirt, trousers) in the phone's views
    cloth_sway_s: float = 0.8  # time scale of the clothing's changes
    kp_outlier_rate: float = 0.02
    kp_miss_rate: float = 0.03
    second_person_rate: float = 0.1
    audio_noise: float = 0.02
    registration_sigma_deg: float = 0.5
    scan_noise_m: float = 0.002

    def override(self, **kwargs: float) -> NoiseProfile:
        known = {f.name for f in fields(self)}
        bad = set(kwargs) - known
        if bad:
            raise ValueError(f"unknown noise parameters {sorted(bad)}")
        return replace(self, **kwargs)


_NO_EM_ERRORS = dict(em_distortion_m=0.0, em_distortion_deg=0.0, em_bias_m=0.0, em_bias_deg=0.0, em_range_sigma_m=0.0,
                     em_range_sigma_deg=0.0)
PROFILES = {
    "paper": NoiseProfile(),
    "white": NoiseProfile(em_pos_sigma_m=0.01 / 3 ** 0.5, em_rot_sigma_deg=2.5, **_NO_EM_ERRORS),
    "clean": NoiseProfile(em_random_phase=False, em_slip_m=0.0, em_slip_deg=0.0, **_NO_EM_ERRORS,
                          em_loss_enter=0.0, arkit_pos_sigma_m=0.0, arkit_rot_sigma_deg=0.0, arkit_drift_m_per_s=0.0,
                          depth_rel_sigma=0.0, depth_hole_fraction=0.0, kp_pixel_sigma=0.0, kp_outlier_rate=0.0,
                          kp_miss_rate=0.0, second_person_rate=0.0, audio_noise=0.0, registration_sigma_deg=0.0,
                          scan_noise_m=0.0, kp_size_sigma=0.0, kp_offset_scale=0.0, kp_offset_sigma_m=0.0,
                          kp_swap_rate=0.0, body_surface_m=0.0, cloth_m=0.0),
}
