"""The synced streams of one sequence: clock offset from the clap and EM resampled to video frames."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from emdb_core.ingest import layout
from emdb_core.ingest.keypoints import SubjectKeypoints, select_subject
from emdb_core.io.artefacts import require
from emdb_core.io.audio import read_wav
from emdb_core.io.em_log import read_em_log
from emdb_core.io.images import read_mask
from emdb_core.io.openpose import read_openpose_folder
from emdb_core.io.record3d import R3DReader
from emdb_core.sync.clap import ClockSync, clock_offset
from emdb_core.sync.resample import SyncedEM, resample_to_frames


@dataclass
class SyncedStreams:
    """The sync artefact of one sequence: ``em``, the EM-local sensor poses at the video frames;
    ``keypoints_2d`` (T, 25, 3) the subject's OpenPose keypoints (x, y [px], confidence) per frame;
    the clock offset (EM minus phone) [s], the clap's times on each clock [s] and the sync's
    confidence (the weaker detection's peak/noise ratio)."""

    em: SyncedEM
    keypoints_2d: np.ndarray
    clock_offset_s: float
    clap_audio_s: float
    clap_em_s: float
    clap_confidence: float

    KEYS = ("frame_times_s", "p_em", "R_em", "q_em_wxyz", "valid", "sensor_names", "clock_offset_s", "clap_audio_s",
            "clap_em_s", "clap_confidence", "keypoints_2d")

    def arrays(self) -> dict[str, np.ndarray]:
        """Flat arrays for an ``.npz`` artefact (:meth:`from_arrays` reads them back)."""
        return {"frame_times_s": self.em.frame_times_s, "p_em": self.em.p, "R_em": self.em.R,
                "q_em_wxyz": self.em.q_wxyz, "valid": self.em.valid, "sensor_names": np.asarray(self.em.sensor_names),
                "clock_offset_s": np.float64(self.clock_offset_s), "clap_audio_s": np.float64(self.clap_audio_s),
                "clap_em_s": np.float64(self.clap_em_s), "clap_confidence": np.float64(self.clap_confidence),
                "keypoints_2d": self.keypoints_2d}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> SyncedStreams:
        require(a, cls.KEYS)
        em = SyncedEM(a["frame_times_s"], a["p_em"], a["R_em"], a["q_em_wxyz"], a["valid"].astype(bool),
                      [str(n) for n in a["sensor_names"]])
        return cls(em, a["keypoints_2d"].astype(np.float64), float(a["clock_offset_s"]), float(a["clap_audio_s"]),
                   float(a["clap_em_s"]), float(a["clap_confidence"]))


@dataclass
class SequenceSync:
    """The sync of one sequence with what found it: the clap detections (``sync``), the EM at the
    video frames, the phone's ``fps`` and the keypoint selection's counts."""

    sync: ClockSync
    em: SyncedEM
    fps: float
    keypoints: SubjectKeypoints

    def streams(self) -> SyncedStreams:
        """What is stored and what the fits read."""
        return SyncedStreams(self.em, self.keypoints.keypoints, self.sync.offset_s, self.sync.audio.time_s,
                             self.sync.em.time_s, self.sync.confidence)


def sync_sequence(seq_dir: Path, max_gap_s: float = 0.1) -> SequenceSync:
    """Clock offset (clap), EM at the video frame times and the subject's keypoints of a raw
    sequence folder."""
    r3d = R3DReader(seq_dir / layout.PHONE_R3D)
    audio, rate = read_wav(seq_dir / layout.AUDIO_WAV)
    log = read_em_log(seq_dir / layout.EM_LOG)
    sync = clock_offset(audio, rate, log, audio_name=str(seq_dir / layout.AUDIO_WAV))
    frames = np.arange(r3d.n_frames) / r3d.meta.fps
    shape = (r3d.meta.height, r3d.meta.width)
    keypoints = select_subject(read_openpose_folder(seq_dir / layout.KEYPOINTS_DIR, r3d.n_frames),
                               lambda i: read_mask(seq_dir / layout.MASKS_DIR / layout.mask_name(i), shape))
    return SequenceSync(sync, resample_to_frames(log, sync.offset_s, frames, max_gap_s), r3d.meta.fps, keypoints)


def clap_signals(streams: SequenceSync, half_window_s: float = 0.4) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """(phone time [s], audio envelope) and (phone time [s], EM wrist kink score) within
    ``half_window_s`` of the clap, the EM shifted by the clock offset: they align when it is right."""
    a, e = streams.sync.audio, streams.sync.em
    t_clap = a.time_s
    sel_a = np.abs(a.signal_t - t_clap) < half_window_s
    t_em = e.signal_t - streams.sync.offset_s
    sel_e = np.abs(t_em - t_clap) < half_window_s
    step = max(1, int(sel_a.sum() // 2000))
    return (a.signal_t[sel_a][::step], a.signal[sel_a][::step]), (t_em[sel_e], e.signal[sel_e])
