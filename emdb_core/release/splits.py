"""EMDB1 and EMDB2 chosen by computed, documented criteria (paper, "Baselines on EMDB").

Candidates are the in-the-wild sequences (location other than ``MVS``), as in the published
splits. Per sequence, from the released fit, the masks and the keypoints:

- ``pose_spread_rad``: RMS deviation of the body pose (axis-angle, 23 joints) from its sequence mean;
- ``occlusion``: 1 - the fraction of the 25 OpenPose keypoints detected (confidence > 0.2),
  over all frames (out-of-view frames count as fully occluded);
- ``local_speed_m_s``: mean speed of the pelvis-aligned joints;
- ``root_path_m`` / ``camera_path_m``: path length of the SMPL root / the phone, sampled once a
  every half second so that frame-to-frame noise adds little length.

EMDB1 ("most challenging"): the ``emdb1_fraction`` of candidates with the highest difficulty, the
mean of the three difficulty features z-scored over the candidates (the paper's 17 of its 58
in-the-wild sequences by default; at least one). EMDB2 ("meaningful global trajectories"):
candidates whose root travels at least ``min_root_path_m`` and whose camera moves at least
``min_camera_path_m``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from emdb_core.evaluation.global_metrics import path_length_m

STUDIO = "MVS"
DIFFICULTY_FEATURES = ("pose_spread_rad", "occlusion", "local_speed_m_s")


@dataclass
class SequenceFeatures:
    name: str
    location: str
    n_frames: int
    pose_spread_rad: float
    occlusion: float
    local_speed_m_s: float
    root_path_m: float
    camera_path_m: float


@dataclass(frozen=True)
class SplitConfig:
    emdb1_fraction: float = 17 / 58
    min_root_path_m: float = 5.0
    min_camera_path_m: float = 1.0
    keypoint_conf: float = 0.2


def sequence_features(name: str, location: str, poses_body: np.ndarray, joints_world: np.ndarray,
                      T_cam_world: np.ndarray, keypoints: np.ndarray, fps: float,
                      cfg: SplitConfig = SplitConfig()) -> SequenceFeatures:
    """Features of one sequence: ``poses_body`` (T, 69), ``joints_world`` (T, 24, 3) [m],
    ``T_cam_world`` (T, 4, 4), ``keypoints`` (T, 25, 3) OpenPose (x, y, confidence)."""
    spread = float(np.sqrt(((poses_body - poses_body.mean(0)) ** 2).reshape(len(poses_body), 23, 3).sum(-1).mean()))
    occlusion = float(1.0 - (keypoints[..., 2] > cfg.keypoint_conf).mean())
    local = joints_world - joints_world[:, :1]
    speed = float(np.linalg.norm(np.diff(local, axis=0), axis=-1).mean() * fps) if len(local) > 1 else 0.0
    cam_centres = -np.einsum("tji,tj->ti", T_cam_world[:, :3, :3], T_cam_world[:, :3, 3])
    half_second = max(1, int(round(fps / 2)))
    return SequenceFeatures(name, location, len(poses_body), spread, occlusion, speed,
                            path_length_m(joints_world[:, 0], half_second), path_length_m(cam_centres, half_second))


def choose_splits(features: list[SequenceFeatures], cfg: SplitConfig = SplitConfig()) -> list[dict]:
    """One row per sequence: its features, ``difficulty`` (NaN for studio sequences), ``emdb1``,
    ``emdb2`` and ``reason``."""
    cand = [f for f in features if f.location != STUDIO]
    X = np.array([[getattr(f, k) for k in DIFFICULTY_FEATURES] for f in cand]).reshape(
        len(cand), len(DIFFICULTY_FEATURES)
    )
    sd = X.std(0) if len(cand) else np.ones(len(DIFFICULTY_FEATURES))
    z = (X - X.mean(0)) / np.where(sd > 0, sd, 1.0) if len(cand) else X
    difficulty = dict(zip([f.name for f in cand], z.mean(1) if len(cand) else []))
    k = max(1, int(round(cfg.emdb1_fraction * len(cand)))) if cand else 0
    emdb1 = set(sorted(difficulty, key=lambda n: -difficulty[n])[:k])
    rows = []
    for f in features:
        studio = f.location == STUDIO
        moves = f.root_path_m >= cfg.min_root_path_m and f.camera_path_m >= cfg.min_camera_path_m
        in2 = not studio and moves
        reason = ("studio sequence (accuracy evaluation only)" if studio else
                  f"difficulty rank {sorted(difficulty, key=lambda n: -difficulty[n]).index(f.name) + 1}/{len(cand)}; "
                  f"root path {f.root_path_m:.1f} m, camera path {f.camera_path_m:.1f} m")
        rows.append({**asdict(f), "difficulty": float(difficulty.get(f.name, np.nan)), "emdb1": f.name in emdb1,
                     "emdb2": in2, "reason": reason})
    return rows
