"""The simulated phone: hand-held trajectory, ARKit-like pose estimates, LiDAR-like depth,
OpenPose-like keypoints and audio with the sync clap."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from emdb_core.geometry.camera import project, rigid
from emdb_core.geometry.rotations import aa_to_matrix, look_at
from emdb_core.io.openpose import write_openpose_frame
from emdb_core.synthetic.profiles import NoiseProfile

AUDIO_RATE_HZ = 16000


def _smooth_edges(x: np.ndarray, width: int) -> np.ndarray:
    k = np.hanning(width)
    k /= k.sum()
    pad = width // 2
    return np.stack([np.convolve(np.pad(x[:, c], pad, mode="edge"), k, mode="valid")[: len(x)]
                     for c in range(x.shape[1])], axis=1)


def phone_trajectory(pelvis_world: np.ndarray, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """True OpenCV camera-to-world poses (T, 4, 4) of a hand-held phone about 3 m away that follows
    the subject's (smoothed) position and circles it by up to +-35 deg; starts at the origin."""
    centre = _smooth_edges(pelvis_world, 91)
    phi = 0.6 * np.sin(np.pi * t / max(t[-1], 1.0)) * rng.choice([-1, 1])
    dist = 3.0 + 0.2 * np.sin(0.3 * t)
    eye = np.stack([centre[:, 0] + dist * np.sin(phi), 0.05 * np.sin(1.3 * t), centre[:, 2] + dist * np.cos(phi)], 1)
    eye -= eye[0]  # ARKit's world origin is where the phone started
    target = pelvis_world + rng.normal(0, 0.01, pelvis_world.shape)
    return np.stack([rigid(look_at(e, g), e) for e, g in zip(eye, target)])


def arkit_estimate(T_true: np.ndarray, fps: float, noise: NoiseProfile, rng: np.random.Generator) -> np.ndarray:
    """ARKit-like estimate of camera-to-world poses (T, 4, 4): smooth noise (~2 cm, < 1 deg) plus a
    slow random-walk drift."""
    n = len(T_true)
    k = np.hanning(9)
    k /= np.sqrt((k ** 2).sum())
    def smooth(x):
        return np.apply_along_axis(lambda c: np.convolve(c, k, mode="same"), 0, x)

    dp = smooth(rng.normal(0, noise.arkit_pos_sigma_m / np.sqrt(3), (n, 3)))
    drift = np.cumsum(rng.normal(0, noise.arkit_drift_m_per_s / np.sqrt(fps), (n, 3)), axis=0)
    dr = smooth(rng.normal(0, np.radians(noise.arkit_rot_sigma_deg) / np.sqrt(3), (n, 3)))
    T = T_true.copy()
    T[:, :3, :3] = aa_to_matrix(dr) @ T[:, :3, :3]
    T[:, :3, 3] += dp + drift
    return T


def lidar_depth(depth_full: np.ndarray, mask: np.ndarray, dw: int, dh: int, noise: NoiseProfile,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Depth (dh, dw) float32 [m] and confidence (0-2): nearest downsampling, noise growing with
    range, random holes, low confidence at silhouette edges, nothing beyond 5 m."""
    d = cv2.resize(depth_full, (dw, dh), interpolation=cv2.INTER_NEAREST).astype(np.float64)
    edge = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    edges = cv2.resize(edge, (dw, dh), interpolation=cv2.INTER_NEAREST) > 0
    d = d * (1 + rng.normal(0, noise.depth_rel_sigma, d.shape))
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


def write_keypoints(folder: Path, frame: int, kp3d_world: np.ndarray, T_cam_world: np.ndarray, K: np.ndarray,
                    width: int, height: int, noise: NoiseProfile, rng: np.random.Generator) -> None:
    """OpenPose-like BODY_25 detections of one frame from where a detector's keypoints lie in the
    world (25, 3): pixel noise of ``kp_size_sigma`` × the person's height in the image, sometimes the
    left and right arm or leg swapped (with full confidence), outliers, misses (and keypoints outside
    the image), sometimes a second person."""
    p_cam = kp3d_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    uv = project(K, p_cam)
    size_px = float(np.ptp(uv[:, 1]))
    uv = uv + rng.normal(0, noise.kp_size_sigma * size_px, (25, 2))
    if rng.random() < noise.kp_swap_rate:
        pairs = np.asarray(SWAPS[int(rng.integers(2))])
        uv[np.r_[pairs[:, 0], pairs[:, 1]]] = uv[np.r_[pairs[:, 1], pairs[:, 0]]]
    conf = rng.uniform(0.6, 0.95, 25)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height) & (p_cam[:, 2] > 0.1)
    out = rng.random(25) < noise.kp_outlier_rate
    uv[out] += rng.uniform(0.15, 0.4, (out.sum(), 2)) * size_px * rng.choice([-1, 1], (out.sum(), 2))
    conf[out] = rng.uniform(0.3, 0.7, out.sum())
    miss = (rng.random(25) < noise.kp_miss_rate) | ~inside
    kp = np.concatenate([uv, conf[:, None]], axis=1)
    kp[miss] = 0.0
    people = [kp]
    if rng.random() < noise.second_person_rate:
        other = kp.copy()
        other[:, :2] = (other[:, :2] - other[8, :2]) * 0.6 + rng.uniform([0, 0], [width, height])
        other[:, 2] *= 0.7
        other[miss] = 0.0
        people.insert(int(rng.integers(2)), other)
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
