"""Writes a raw capture root (and, apart, its ground truth) for N subjects x M procedural sequences,
or one sequence per recorded motion file (subjects grouped by the files' gender and betas).

Raw layout (what the pipeline reads)::

    RAW/rig/apriltag_recording/{em.parquet, cameras.json, meta.json, images/cam*/%05d.jpg}
    RAW/P{k}/subject.json
    RAW/P{k}/studio/{cameras.json, scan.ply, scan_keypoints/cam*/000000000000_keypoints.json}
    RAW/P{k}/calibration/{em.parquet, registration.npz, meta.json, source_tag/cam*/%05d.jpg}
    RAW/P{k}/phone_tag/{arkit_poses.json, meta.json, images/cam*/%05d.jpg}
    RAW/P{k}/{NN}_{activity}/{em.parquet, phone.r3d, audio.wav, keypoints/*.json, masks/%05d.png, meta.json}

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
from emdb_core.ingest import layout
from emdb_core.ingest.layout import sequence_folder
from emdb_core.io.emdb_pickle import EMDB_FPS
from emdb_core.synthetic.apriltag_recordings import studio_cameras, write_phone_tag_recording, write_rig_recording
from emdb_core.synthetic.em_errors import EMHardware
from emdb_core.synthetic.motion import BLEND_START_S, ProceduralMotion
from emdb_core.synthetic.profiles import PROFILES, NoiseProfile
from emdb_core.synthetic.recorded_motion import RecordedMotion, motion_files, read_motion
from emdb_core.synthetic.sequence import write_sequence
from emdb_core.synthetic.studio_subject import write_calibration, write_scan
from emdb_core.synthetic.subject import MotionSource, make_subject

STUDIO_ACTIVITIES = ("arm_rotations", "leg_raises", "jumps", "range_of_motion", "crouches")
WILD_ACTIVITIES = ("walk_loop", "jog_circle", "lunges", "stairs")
SOURCE_V_OFFSET_M = np.array([0.0, 0.0, 0.03])  # the source's strap holds it 3 cm off the lower back
# A small capture's studio and phone (the test suite's, and the benchmarks' smoke sizes): 4 studio
# cameras, a 160×120 phone, 3 s Apriltag recordings at 10 fps; noise and hardware as configured.
SMALL_CAPTURE = dict(studio_cameras=4, width=160, height=120, apriltag_seconds=3.0, studio_fps=10.0,
                     calibration_fps=10.0)


@dataclass
class SimConfig:
    out: Path
    gt_out: Path
    subjects: int = 2
    sequences: int = 2
    seconds: float = 10.0
    sequence_seconds: tuple[float, ...] = ()  # lengths [s] of the sequences in order, cycled (replaces seconds)
    width: int = 320
    height: int = 240
    fps: float = EMDB_FPS
    seed: int = 0
    profile: str = "paper"
    studio_cameras: int = 8
    studio_width: int = 1280
    studio_height: int = 720
    studio_fps: float = 10.0  # the 15 s Apriltag recordings (rig, phone)
    calibration_fps: float = 30.0  # the 3 s body-calibration sequence
    apriltag_seconds: float = 15.0
    calibration_seconds: float = 3.0
    calibration_movement_s: float = 0.0  # the joint-centre movement after the filmed calibration (0: none)
    studio_sequences: int = 1  # the first this many sequences of each subject are studio (MVS) sequences
    motions: list[Path] = field(default_factory=list)  # recorded motion files or folders (replace the activities)
    activities: tuple[str, ...] = ()  # procedural activities to cycle through (default: the studio and wild pools)
    overrides: dict = field(default_factory=dict)

    @property
    def noise(self) -> NoiseProfile:
        if self.profile not in PROFILES:
            raise ValueError(f"unknown profile {self.profile!r}; known: {sorted(PROFILES)}")
        return PROFILES[self.profile].override(**self.overrides)

    def plan(self) -> list[PlannedSubject]:
        """Subjects and their sequences: N × M procedural ones, or one per recorded motion (read and
        checked here, before anything is written); each subject's first ``studio_sequences`` are
        studio sequences."""
        if self.motions:
            groups: dict[tuple, list[RecordedMotion]] = {}
            for path in motion_files(self.motions):
                m = read_motion(path)
                groups.setdefault((m.gender, tuple(np.round(m.betas, 4))), []).append(m)
            subjects = [(g[0].gender, np.asarray(g[0].betas), [(m.name, m, m.name, BLEND_START_S + m.seconds)
                                                                for m in g]) for g in groups.values()]
        else:
            subjects = []
            for k in range(self.subjects):
                seqs = []
                for s in range(self.sequences):
                    pool = self.activities or (STUDIO_ACTIVITIES if s < self.studio_sequences else WILD_ACTIVITIES)
                    activity = pool[(k * self.sequences + s if self.activities else k + s) % len(pool)]
                    lengths = self.sequence_seconds or (self.seconds,)
                    seqs.append((activity, activity, activity, lengths[(k * self.sequences + s) % len(lengths)]))
                subjects.append(("male" if k % 2 == 0 else "female", None, seqs))
        return [
            PlannedSubject(
                f"P{k}",
                gender,
                betas,
                [
                    PlannedSequence(
                        sequence_folder(s, label),
                        motion,
                        activity,
                        "MVS" if s < self.studio_sequences else "outdoor",
                        seconds,
                    )
                    for s, (label, motion, activity, seconds) in enumerate(seqs)
                ],
            )
            for k, (gender, betas, seqs) in enumerate(subjects)
        ]


@dataclass
class PlannedSequence:
    """``motion``: an activity name or a recorded motion; ``activity`` labels it; ``seconds`` [s]."""

    name: str
    motion: str | RecordedMotion
    activity: str
    location: str
    seconds: float


@dataclass
class PlannedSubject:
    name: str
    gender: str
    betas: np.ndarray | None
    sequences: list[PlannedSequence]


def simulate(cfg: SimConfig) -> Iterator[str]:
    """Write the whole capture; yields a description of each unit of work as it completes."""
    noise = cfg.noise
    plan = cfg.plan()
    models = {g: BodyModel(g) for g in sorted({p.gender for p in plan})}
    cams = studio_cameras(cfg.studio_cameras, cfg.studio_width, cfg.studio_height)
    hardware = EMHardware.draw(noise, np.random.default_rng([cfg.seed, 3]))
    rig = write_rig_recording(
        cfg.out / layout.RIG_DIR / layout.APRILTAG_RECORDING_DIR,
        cfg.gt_out / layout.RIG_DIR,
        cams,
        cfg.apriltag_seconds,
        cfg.studio_fps,
        noise,
        hardware,
        np.random.default_rng([cfg.seed, 1]),
    )
    yield "rig apriltag recording"
    for k, planned in enumerate(plan):
        model = models[planned.gender]
        subject = make_subject(planned.name, planned.gender, np.random.default_rng([cfg.seed, k, 0]), model, noise,
                               SOURCE_V_OFFSET_M, planned.betas)
        base, gt = cfg.out / subject.name, cfg.gt_out / subject.name
        rng = np.random.default_rng([cfg.seed, k, 1])
        atomic_write_json(base / layout.SUBJECT_JSON, {"name": subject.name, "gender": subject.gender,
                                                  "sensor_names": subject.sensors.names})
        write_scan(base / layout.STUDIO_DIR, subject, cams, noise, rng)
        write_calibration(
            base / layout.CALIBRATION_DIR,
            gt / "calibration_truth.json",
            subject,
            cams,
            rig,
            cfg.calibration_seconds,
            cfg.calibration_fps,
            noise,
            hardware,
            rng,
            cfg.calibration_movement_s,
        )
        write_phone_tag_recording(base / layout.PHONE_TAG_DIR, gt / "phone_tag_truth.json", cams, cfg.apriltag_seconds,
                                  cfg.studio_fps, noise, rng)
        atomic_write_json(gt / "truth.json", {
            "gender": subject.gender, "betas": subject.betas.tolist(), "sensor_names": subject.sensors.names,
            "v_offset": subject.v_offset[:-1].tolist(), "Q_offset": subject.Q_offset[:-1].tolist(),
            "source_v_offset": subject.v_offset[-1].tolist(), "source_Q_offset": subject.Q_offset[-1].tolist()})
        yield f"{subject.name} studio scan, calibration and phone-tag recording"
        for s, seq in enumerate(planned.sequences):
            seq_rng = np.random.default_rng([cfg.seed, k, 2, s])
            motion: MotionSource = (seq.motion.placed(model) if isinstance(seq.motion, RecordedMotion)
                                    else ProceduralMotion(seq.motion, int(seq_rng.integers(1 << 30))))
            write_sequence(base / seq.name, gt / seq.name, subject, seq.name, motion, seq.activity, seq.location,
                           seq.seconds, cfg.fps, cfg.width, cfg.height, noise, hardware, seq_rng)
            yield f"{subject.name}/{seq.name}"
