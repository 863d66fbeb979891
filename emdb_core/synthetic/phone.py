"""The simulated phone: hand-held trajectory, ARKit-like pose estimates, LiDAR-like depth,
OpenPose-like keypoints and audio with the sync clap.

Each error has its time structure (``docs/simulator.md`` gives the sources): a part new in every
frame and a part that changes slowly, drawn with :func:`smooth_in_time`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from emdb_core.geometry.camera import project, rigid
from emdb_core.geometry.rotations import aa_to_matrix, look_at
from emdb_core.io.emdb_pickle import EMDB_FPS
from emdb_core.io.openpose import write_openpose_frame
from emdb_core.synthetic.processes import bursts, smooth_in_time
from emdb_core.synthetic.profiles import NoiseProfile
from emdb_core.synthetic.smooth_field import SmoothField

AUDIO_RATE_HZ = 16000


def _smooth_edges(x: np.ndarray, width: int) -> np.ndarray:
    k = np.hanning(width)
    k /= k.sum()
    pad = width // 2
    return np.stack([np.convolve(np.pad(x[:, c], pad, mode="edge"), k, mode="valid")[: len(x)]
                     for c in range(x.shape[1])], axis=1)


def phone_trajectory(pelvis_world: np.ndarray, t: np.ndarray, noise: NoiseProfile,
                     rng: np.random.Generator) -> np.ndarray:
    """True OpenCV camera-to-world poses (T, 4, 4) of a hand-held phone about 3 m away that follows
    the subject's (smoothed) position and circles it by up to +-35 deg; starts at the origin. The
    hand aims at the pelvis with a smooth sway (``phone_sway_m`` at the pelvis, time scale
    ``phone_sway_s``); physiological tremor moves a hand by micrometres and is left out."""
    centre = _smooth_edges(pelvis_world, 91)
    phi = 0.6 * np.sin(np.pi * t / max(t[-1], 1.0)) * rng.choice([-1, 1])
    dist = 3.0 + 0.2 * np.sin(0.3 * t)
    eye = np.stack([centre[:, 0] + dist * np.sin(phi), 0.05 * np.sin(1.3 * t), centre[:, 2] + dist * np.cos(phi)], 1)
    eye -= eye[0]  # ARKit's world origin is where the phone started
    target = pelvis_world + smooth_in_time(rng, t, 3, noise.phone_sway_s, noise.phone_sway_m / np.sqrt(3))
    return np.stack([rigid(look_at(e, g), e) for e, g in zip(eye, target)])


def arkit_estimate(T_true: np.ndarray, fps: float, noise: NoiseProfile, rng: np.random.Generator) -> np.ndarray:
    """ARKit-like estimate of camera-to-world poses (T, 4, 4), the true ones ``T_true`` at ``fps``
    plus three errors of a visual-inertial tracker: a slow wobble (RMS ``arkit_pos_sigma_m``,
    ``arkit_rot_sigma_deg``; time scale ``arkit_wobble_s``), a drift that integrates a slowly varying
    velocity error (RMS ``arkit_drift_m_per_s``, time scale ``arkit_drift_s``), and a small part new
    in every frame (``arkit_jitter_m``, ``arkit_jitter_deg``). Amplitudes are 3-D RMS."""
    n = len(T_true)
    t = np.arange(n) / fps
    axis = np.sqrt(3.0)
    velocity = smooth_in_time(rng, t, 3, noise.arkit_drift_s, noise.arkit_drift_m_per_s / axis)
    drift = np.cumsum(velocity, axis=0) / fps
    dp = (smooth_in_time(rng, t, 3, noise.arkit_wobble_s, noise.arkit_pos_sigma_m / axis) + drift
          + rng.normal(0, noise.arkit_jitter_m / axis, (n, 3)))
    dr = (smooth_in_time(rng, t, 3, noise.arkit_wobble_s, np.radians(noise.arkit_rot_sigma_deg) / axis)
          + rng.normal(0, np.radians(noise.arkit_jitter_deg) / axis, (n, 3)))
    T = T_true.copy()
    T[:, :3, :3] = aa_to_matrix(dr) @ T[:, :3, :3]
    T[:, :3, 3] += dp
    return T


class LidarError:
    """The relative depth error of a LiDAR depth map over image and time: a field over (image x,
    image y, time) with RMS ``depth_rel_sigma``, correlated over the spacing of the sensor's dot grid
    (``depth_dot_spacing``, a fraction of the image width) and over ``depth_time_s``, plus
    ``depth_white_rel_sigma`` new in every pixel and frame."""

    def __init__(self, noise: NoiseProfile, rng: np.random.Generator) -> None:
        self.noise, self.rng = noise, rng
        self.field = SmoothField.draw(rng, 3, 1, 1.0, noise.depth_rel_sigma) if noise.depth_rel_sigma else None

    def __call__(self, dw: int, dh: int, t_s: float) -> np.ndarray:
        """Relative error (dh, dw) at time ``t_s`` [s]. The field is evaluated at a quarter of the
        dot spacing and resized (bilinear), as the sensor's own depth is interpolated between dots."""
        white = self.rng.normal(0, self.noise.depth_white_rel_sigma, (dh, dw))
        if self.field is None:
            return white
        step = 4.0 / self.noise.depth_dot_spacing  # grid columns over the image width
        gw, gh = int(np.ceil(step)) + 1, int(np.ceil(step * dh / dw)) + 1
        v, u = np.mgrid[0:gh, 0:gw] / 4.0  # in dot spacings
        x = np.stack([u, v, np.full(u.shape, t_s / self.noise.depth_time_s)], axis=-1)
        smooth = cv2.resize(self.field(x)[..., 0], (dw, dh), interpolation=cv2.INTER_LINEAR)
        return smooth + white


def lidar_depth(depth_full: np.ndarray, mask: np.ndarray, dw: int, dh: int, error: np.ndarray, noise: NoiseProfile,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Depth (dh, dw) float32 [m] and confidence (0-2): nearest downsampling, the relative error
    ``error`` (dh, dw) (a :class:`LidarError` draw), random holes, low confidence at silhouette
    edges, nothing beyond 5 m."""
    d = cv2.resize(depth_full, (dw, dh), interpolation=cv2.INTER_NEAREST).astype(np.float64)
    edge = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    edges = cv2.resize(edge, (dw, dh), interpolation=cv2.INTER_NEAREST) > 0
    d = d * (1 + error)
    conf = np.full(d.shape, 2, np.uint8)
    conf[edges | (d > 4.0)] = 1
    holes = (
        cv2.dilate((rng.random(d.shape) < noise.depth_hole_fraction).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    )
    invalid = holes | ~np.isfinite(d) | (d > 5.0)
    d[invalid] = 0.0
    conf[invalid] = 0
    return d.astype(np.float32), conf


# BODY_25 left/right pairs a detector confuses when it swaps the arms or the legs
SWAPS = ((2, 5), (3, 6), (4, 7)), ((9, 12), (10, 13), (11, 14), (19, 22), (20, 23), (21, 24))


def _held_per_run(events: np.ndarray, draws: np.ndarray) -> np.ndarray:
    """``draws`` (T,) with each run of ``events`` (T,) bool holding the draw of its first frame."""
    held = draws.copy()
    starts = np.flatnonzero(events & ~np.r_[False, events[:-1]])
    for s0, s1 in zip(starts, [*starts[1:], len(events)]):
        held[s0:s1] = draws[s0]
    return held


@dataclass(frozen=True)
class DetectorErrors:
    """A keypoint detector's errors over one sequence's T frames, drawn once (``docs/simulator.md``).
    Offsets are fractions of the person's height in the image.

    - ``error`` (T, 25, 2): RMS ``kp_size_sigma``, of which the share ``kp_white_share`` of the
      variance is new in every frame and the rest follows the person's appearance (``kp_time_s``).
    - Failures come in runs (mean ``kp_failure_s``), as the poses that cause them last: ``outlier``
      (T, 25) with its ``outlier_offset`` (T, 25, 2), ``miss`` (T, 25), ``swap`` (T,) with the
      ``swap_group`` (T,) of :data:`SWAPS` swapped, ``second`` (T,) a bystander beside the
      subject, ``second_at`` (T,) of the image width to the side, listed first where ``second_first`` (T,).
    - ``conf`` (T, 25): the detector's confidences, also following the appearance."""

    error: np.ndarray
    outlier: np.ndarray
    outlier_offset: np.ndarray
    miss: np.ndarray
    swap: np.ndarray
    swap_group: np.ndarray
    second: np.ndarray
    second_at: np.ndarray
    second_first: np.ndarray
    conf: np.ndarray

    @classmethod
    def draw(cls, t: np.ndarray, noise: NoiseProfile, rng: np.random.Generator) -> DetectorErrors:
        """The errors at frame times ``t`` (T,) [s]."""
        n = len(t)
        fps = 1.0 / float(np.median(np.diff(t))) if n > 1 else EMDB_FPS
        run = noise.kp_failure_s * fps
        white = np.sqrt(noise.kp_white_share) * noise.kp_size_sigma
        slow = np.sqrt(1.0 - noise.kp_white_share) * noise.kp_size_sigma
        error = smooth_in_time(rng, t, 50, noise.kp_time_s, slow).reshape(n, 25, 2) + rng.normal(0, white, (n, 25, 2))
        # an outlier lands 15-40 % of the height away, in a direction that drifts with the appearance
        direction = smooth_in_time(rng, t, 50, noise.kp_time_s, 1.0).reshape(n, 25, 2)
        reach = rng.uniform(0.15, 0.4, (1, 25, 1))
        outlier_offset = reach * direction / np.maximum(np.linalg.norm(direction, axis=-1, keepdims=True), 1e-9)
        swap = bursts(rng, n, (), noise.kp_swap_rate, run)
        conf = np.clip(0.775 + smooth_in_time(rng, t, 25, noise.kp_time_s, 0.1), 0.6, 0.95)
        second = bursts(rng, n, (), noise.second_person_rate, run)
        # a bystander stands beside the subject, on one side per appearance, and wanders slowly
        side = _held_per_run(second, rng.choice([-1.0, 1.0], size=n))
        second_at = side * (0.35 + 0.1 * np.tanh(smooth_in_time(rng, t, 1, 2.0, 1.0)[:, 0]))
        return cls(error, bursts(rng, n, (25,), noise.kp_outlier_rate, run), outlier_offset,
                   bursts(rng, n, (25,), noise.kp_miss_rate, run), swap, _held_per_run(swap, rng.integers(2, size=n)),
                   second, second_at, rng.random(n) < 0.5, conf)


def write_keypoints(folder: Path, frame: int, kp3d_world: np.ndarray, T_cam_world: np.ndarray, K: np.ndarray,
                    width: int, height: int, detector: DetectorErrors) -> None:
    """OpenPose-like BODY_25 detections of one frame from where a detector's keypoints lie in the
    world (25, 3), with the ``detector``'s errors of that frame: offsets × the person's height in
    the image, the left and right arm or leg swapped (with full confidence), outliers, misses (and
    keypoints outside the image), a second person."""
    p_cam = kp3d_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    uv = project(K, p_cam)
    size_px = float(np.ptp(uv[:, 1]))
    uv = uv + detector.error[frame] * size_px
    if detector.swap[frame]:
        pairs = np.asarray(SWAPS[int(detector.swap_group[frame])])
        uv[np.r_[pairs[:, 0], pairs[:, 1]]] = uv[np.r_[pairs[:, 1], pairs[:, 0]]]
    conf = detector.conf[frame].copy()
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height) & (p_cam[:, 2] > 0.1)
    out = detector.outlier[frame]
    uv[out] += detector.outlier_offset[frame, out] * size_px
    conf[out] = 0.5 * conf[out]
    miss = detector.miss[frame] | ~inside
    kp = np.concatenate([uv, conf[:, None]], axis=1)
    kp[miss] = 0.0
    people = [kp]
    if detector.second[frame]:
        other = kp.copy()
        other[:, :2] = (other[:, :2] - other[8, :2]) * 0.6 + other[8, :2] + [detector.second_at[frame] * width, 0.0]
        other[:, 2] *= 0.7
        other[miss] = 0.0
        people.insert(0 if detector.second_first[frame] else 1, other)
    write_openpose_frame(folder, frame, people)


def clap_audio(seconds: float, clap_s: float, noise: NoiseProfile, rng: np.random.Generator) -> np.ndarray:
    """Mono samples at :data:`AUDIO_RATE_HZ`: low-passed background noise and a 40 ms clap burst
    (6 ms decay) starting at ``clap_s`` on the phone clock."""
    n = int(seconds * AUDIO_RATE_HZ)
    x = np.convolve(rng.normal(0, noise.audio_noise, n), np.ones(8) / 8, mode="same") * 3
    i0 = int(round(clap_s * AUDIO_RATE_HZ))
    k = np.arange(int(0.04 * AUDIO_RATE_HZ))
    burst = rng.normal(0, 1, len(k)) * np.exp(-k / (0.006 * AUDIO_RATE_HZ)) * 0.8
    x[i0:i0 + len(k)] += burst[: max(0, n - i0)]
    return np.clip(x, -1, 1)
