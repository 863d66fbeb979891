"""Rig calibration from a raw ``rig/apriltag_recording`` folder: track the tags, pair them with the
timecode-synced EM samples, solve the source offset."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from emdb_core.calibration.source_offsets import SourceOffsets, solve_source_offsets
from emdb_core.calibration.tag_tracking import TagTrack, track_tags
from emdb_core.ingest import layout
from emdb_core.io.em_log import read_em_log
from emdb_core.io.errors import InputFileError
from emdb_core.io.studio import read_studio_cameras
from emdb_core.sync.resample import resample_to_frames


def read_recording_meta(folder: Path) -> dict:
    """``meta.json`` of a studio recording, with the keys every recording needs checked."""
    path = folder / layout.META_JSON
    try:
        meta = json.loads(path.read_text())
        float(meta["fps"]), int(meta["n_frames"]), float(meta["tag_size_m"])
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise InputFileError(path, f"malformed recording metadata ({type(exc).__name__}: {exc})") from None
    return meta


def frame_times(meta: dict) -> np.ndarray:
    return np.arange(int(meta["n_frames"])) / float(meta["fps"])


def calibrate_rig(folder: Path, progress: Callable[[int, int], None] | None = None,
                  single_view_weight: float = 0.1) -> tuple[SourceOffsets, TagTrack]:
    """O_0 and O_s from the rig's Apriltag recording. Tag poses seen by one camera only (mirror
    ambiguity, depth from the tag's apparent size) weigh ``single_view_weight``."""
    meta = read_recording_meta(folder)
    cams = read_studio_cameras(folder / layout.CAMERAS_JSON)
    log = read_em_log(folder / layout.EM_LOG)
    ids = meta["tag_ids"]
    sensor_tags = [int(ids[name]) for name in log.sensor_names]
    track = track_tags(folder / layout.IMAGES_DIR, cams, int(meta["n_frames"]), [int(ids["source"])] + sensor_tags,
                       float(meta["tag_size_m"]), progress)
    em = resample_to_frames(log, float(meta["em_time_of_frame0_s"]), frame_times(meta),
                            max_gap_s=1.5 / float(meta["fps"]))
    weights = np.where(track.views >= 2, 1.0, single_view_weight)
    return solve_source_offsets(track.T_world_tag, em.p, em.R, weights), track
