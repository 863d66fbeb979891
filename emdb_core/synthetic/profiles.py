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
    phone_sway_m: float = 0.01  # the hand's aim wanders smoothly about the pelvis (3-D RMS there)
    phone_sway_s: float = 1.0  # its time scale
    # ARKit (docs/simulator.md): 3-D RMS of each part; the slow ones sized on the paper's 1.8 cm /
    # 0.4 deg against Apriltag tracking over 15 s
    arkit_pos_sigma_m: float = 0.02  # slow wobble of the position
    arkit_rot_sigma_deg: float = 0.5  # slow wobble of the orientation
    arkit_wobble_s: float = 0.7  # its time scale: corrections that settle in 0.5-1 s
    arkit_drift_m_per_s: float = 0.003  # velocity error that the drift integrates
    arkit_drift_s: float = 5.0  # its time scale
    arkit_jitter_m: float = 0.0002  # new in every frame: the filter's share of one frame's visual fix
    arkit_jitter_deg: float = 0.005
    depth_rel_sigma: float = 0.004  # LiDAR's depth error shared by the pixels between dots (1.2 cm at 3 m)
    depth_dot_spacing: float = 1 / 24  # the dot grid's spacing, a fraction of the image width
    depth_time_s: float = 0.5  # time scale of one dot's error (ARKit fuses depth over frames)
    depth_white_rel_sigma: float = 0.005  # new in every pixel and frame (range noise, interpolation)
    depth_hole_fraction: float = 0.03
    kp_pixel_sigma: float = 2.0  # studio scan keypoints [px]
    kp_size_sigma: float = 0.01  # phone keypoint noise, fraction of the person's height in the image
    kp_white_share: float = 0.1  # the share of its variance new in every frame
    kp_time_s: float = 0.25  # the rest follows the person's appearance on this time scale
    kp_offset_scale: float = 1.0  # scales the detector's systematic keypoint offsets (person.KEYPOINT_OFFSETS)
    kp_offset_sigma_m: float = 0.005  # per-subject variation of those offsets, per axis
    kp_swap_rate: float = 0.01  # share of the frames where the detector swaps the left and right arm or leg
    body_surface_m: float = 0.012  # RMS person-specific surface offset along the normal
    body_surface_length_m: float = 0.12
    cloth_m: float = 0.02  # mean thickness of loose clothing (shirt, trousers) in the phone's views
    cloth_sway_s: float = 0.8  # time scale of the clothing's changes
    kp_failure_s: float = 0.3  # swaps, outliers, misses and a bystander last this long on average
    kp_outlier_rate: float = 0.02
    kp_miss_rate: float = 0.03
    second_person_rate: float = 0.1
    audio_noise: float = 0.02
    registration_sigma_deg: float = 0.5
    scan_noise_m: float = 0.002
    scan_cloth_m: float = 0.004  # the scan's tight clothing: mean thickness, the registration's assumption
    scan_cloth_spread_m: float = 0.002  # its variation with height (seams, waistband, folds): 2-6 mm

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
                          arkit_jitter_m=0.0, arkit_jitter_deg=0.0, depth_rel_sigma=0.0, depth_white_rel_sigma=0.0,
                          depth_hole_fraction=0.0, kp_pixel_sigma=0.0, kp_outlier_rate=0.0,
                          kp_miss_rate=0.0, second_person_rate=0.0, audio_noise=0.0, registration_sigma_deg=0.0,
                          scan_noise_m=0.0, scan_cloth_spread_m=0.0, kp_size_sigma=0.0, kp_offset_scale=0.0,
                          kp_offset_sigma_m=0.0, kp_swap_rate=0.0, body_surface_m=0.0, cloth_m=0.0),
}
