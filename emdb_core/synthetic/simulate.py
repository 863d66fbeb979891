"""Writes a raw capture root (and, apart, its ground truth) for N subjects x M sequences.

Raw layout (what the pipeline reads)::

    RAW/rig/apriltag_recording/{em.parquet, cameras.json, meta.json, images/cam*/%05d.jpg}
    RAW/P{k}/subject.json
    RAW/P{k}/studio/{cameras.json, scan.ply, scan_keypoints/cam*/000000000000_keypoints.json}
    RAW/P{k}/calibration/{em.parquet, registration.npz, meta.json, source_tag/cam*/%05d.jpg}
    RAW/P{k}/phone_tag/{arkit_poses.json, meta.json, images/cam*/%05d.jpg}
    RAW/P{k}/seq{NN}_{activity}/{em.parquet, phone.r3d, audio.wav, keypoints/*.json, masks/%05d.png, meta.json}

Ground truth (only evaluation reads it)::

    GT/rig/truth.json                       source and tag offsets, true tag tracks
    GT/P{k}/truth.json                      betas, true skin-to-sensor offsets
    GT/P{k}/phone_tag_truth.json            ARKit-to-studio transform, phone-to-tag offset
    GT/P{k}/calibration_truth.json          true body poses and source-tag track of the calibration
    GT/P{k}/{seq}/P{k}_{seq}_data.pkl       EMDB release layout (world = the phone's ARKit frame)
    GT/P{k}/{seq}/truth.json                clock offset, clap times, ARKit estimate
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from emdb_core.atomic import atomic_write_json
from emdb_core.body.model import BodyModel
from emdb_core.synthetic.apriltag_recordings import studio_cameras, write_phone_tag_recording, write_rig_recording
from emdb_core.synthetic.profiles import PROFILES, NoiseProfile
from emdb_core.synthetic.sequence import write_sequence
from emdb_core.synthetic.studio_subject import write_calibration, write_scan
from emdb_core.synthetic.subject import make_subject

STUDIO_ACTIVITIES = ("arm_rotations", "leg_raises", "jumps", "range_of_motion", "crouches")
WILD_ACTIVITIES = ("walk_loop", "jog_circle", "lunges", "stairs")
SOURCE_V_OFFSET_M = np.array([0.0, 0.0, 0.03])  # the source's strap holds it 3 cm off the lower back


@dataclass
class SimConfig:
    out: Path
    gt_out: Path
    subjects: int = 2
    sequences: int = 2
    seconds: float = 10.0
    width: int = 320
    height: int = 240
    fps: float = 30.0
    seed: int = 0
    profile: str = "paper"
    studio_cameras: int = 8
    studio_width: int = 1280
    studio_height: int = 720
    studio_fps: float = 10.0  # the 15 s Apriltag recordings (rig, phone)
    calibration_fps: float = 30.0  # the 3 s body-calibration sequence
    apriltag_seconds: float = 15.0
    calibration_seconds: float = 3.0
    overrides: dict = field(default_factory=dict)

    @property
    def noise(self) -> NoiseProfile:
        if self.profile not in PROFILES:
            raise ValueError(f"unknown profile {self.profile!r}; known: {sorted(PROFILES)}")
        return PROFILES[self.profile].override(**self.overrides)

    def plan(self) -> list[tuple[str, str, str]]:
        """(subject, sequence, location) per sequence; each subject's first is a studio sequence."""
        out = []
        for k in range(self.subjects):
            for s in range(self.sequences):
                pool = STUDIO_ACTIVITIES if s == 0 else WILD_ACTIVITIES
                activity = pool[(k + s) % len(pool)]
                out.append((f"P{k}", f"seq{s:02d}_{activity}", "MVS" if s == 0 else "outdoor"))
        return out


def simulate(cfg: SimConfig) -> Iterator[str]:
    """Write the whole capture; yields a description of each unit of work as it completes."""
    noise = cfg.noise
    models = {g: BodyModel(g) for g in ("male", "female")}
    cams = studio_cameras(cfg.studio_cameras, cfg.studio_width, cfg.studio_height)
    rig = write_rig_recording(cfg.out / "rig" / "apriltag_recording", cfg.gt_out / "rig", cams, cfg.apriltag_seconds,
                              cfg.studio_fps, noise, np.random.default_rng([cfg.seed, 1]))
    yield "rig apriltag recording"
    plan = cfg.plan()
    for k in range(cfg.subjects):
        gender = "male" if k % 2 == 0 else "female"
        subject = make_subject(f"P{k}", gender, np.random.default_rng([cfg.seed, k, 0]), models[gender])
        subject.v_offset[-1] = SOURCE_V_OFFSET_M
        subject.Q_offset[-1] = np.eye(3)
        base, gt = cfg.out / subject.name, cfg.gt_out / subject.name
        rng = np.random.default_rng([cfg.seed, k, 1])
        atomic_write_json(base / "subject.json", {"name": subject.name, "gender": subject.gender,
                                                  "sensor_names": subject.sensors.names})
        write_scan(base / "studio", subject, cams, noise, rng)
        write_calibration(base / "calibration", gt / "calibration_truth.json", subject, cams, rig, cfg.calibration_seconds, cfg.calibration_fps, noise,
                          rng)
        write_phone_tag_recording(base / "phone_tag", gt / "phone_tag_truth.json", cams, cfg.apriltag_seconds,
                                  cfg.studio_fps, noise, rng)
        atomic_write_json(gt / "truth.json", {
            "gender": subject.gender, "betas": subject.betas.tolist(), "sensor_names": subject.sensors.names,
            "v_offset": subject.v_offset[:-1].tolist(), "Q_offset": subject.Q_offset[:-1].tolist(),
            "source_v_offset": subject.v_offset[-1].tolist(), "source_Q_offset": subject.Q_offset[-1].tolist()})
        yield f"{subject.name} studio scan, calibration and phone-tag recording"
        for s, (_, name, location) in enumerate(p for p in plan if p[0] == subject.name):
            write_sequence(base / name, gt / name, subject, name, name.split("_", 1)[1], location, cfg.seconds,
                           cfg.fps, cfg.width, cfg.height, noise, np.random.default_rng([cfg.seed, k, 2, s]))
            yield f"{subject.name}/{name}"
