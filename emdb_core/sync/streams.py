"""The synced streams of one sequence: clock offset from the clap and EM resampled to video frames."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from emdb_core.ingest.keypoints import SubjectKeypoints, select_subject
from emdb_core.io.audio import read_wav
from emdb_core.io.em_log import read_em_log
from emdb_core.io.images import read_mask
from emdb_core.io.openpose import read_openpose_folder
from emdb_core.io.record3d import R3DReader
from emdb_core.sync.clap import ClockSync, clock_offset
from emdb_core.sync.resample import SyncedEM, resample_to_frames


@dataclass
class SyncedStreams:
    """Clock sync, EM at the video frames and the subject's OpenPose keypoints per frame."""

    sync: ClockSync
    em: SyncedEM
    fps: float
    keypoints: SubjectKeypoints

    def arrays(self) -> dict[str, np.ndarray]:
        """Flat arrays for an ``.npz`` artefact."""
        return {"frame_times_s": self.em.frame_times_s, "p_em": self.em.p, "R_em": self.em.R,
                "q_em_wxyz": self.em.q_wxyz, "valid": self.em.valid, "sensor_names": np.asarray(self.em.sensor_names),
                "clock_offset_s": np.float64(self.sync.offset_s), "clap_audio_s": np.float64(self.sync.audio.time_s),
                "clap_em_s": np.float64(self.sync.em.time_s), "clap_confidence": np.float64(self.sync.confidence),
                "keypoints_2d": self.keypoints.keypoints}


def sync_sequence(seq_dir: Path, max_gap_s: float = 0.1) -> SyncedStreams:
    """Clock offset (clap), EM at the video frame times and the subject's keypoints of a raw
    sequence folder."""
    r3d = R3DReader(seq_dir / "phone.r3d")
    audio, rate = read_wav(seq_dir / "audio.wav")
    log = read_em_log(seq_dir / "em.parquet")
    sync = clock_offset(audio, rate, log, audio_name=str(seq_dir / "audio.wav"))
    frames = np.arange(r3d.n_frames) / r3d.meta.fps
    shape = (r3d.meta.height, r3d.meta.width)
    keypoints = select_subject(read_openpose_folder(seq_dir / "keypoints", r3d.n_frames),
                               lambda i: read_mask(seq_dir / "masks" / f"{i:05d}.png", shape))
    return SyncedStreams(sync, resample_to_frames(log, sync.offset_s, frames, max_gap_s), r3d.meta.fps, keypoints)


def clap_signals(streams: SyncedStreams, half_window_s: float = 0.4) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """(phone time [s], audio envelope) and (phone time [s], EM wrist kink score) within
    ``half_window_s`` of the clap, the EM shifted by the clock offset: they align when it is right."""
    a, e = streams.sync.audio, streams.sync.em
    t_clap = a.time_s
    sel_a = np.abs(a.signal_t - t_clap) < half_window_s
    t_em = e.signal_t - streams.sync.offset_s
    sel_e = np.abs(t_em - t_clap) < half_window_s
    step = max(1, int(sel_a.sum() // 2000))
    return (a.signal_t[sel_a][::step], a.signal[sel_a][::step]), (t_em[sel_e], e.signal[sel_e])
