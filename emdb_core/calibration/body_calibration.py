"""Per-subject body calibration from a raw ``P{k}/calibration`` folder: the source tag tracked in
the studio, EM moved to the studio frame with O_0, offsets solved against the studio registration."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from emdb_core.calibration.rig import frame_times, read_recording_meta
from emdb_core.calibration.skin_offsets import SkinOffsets, em_to_world, solve_skin_offsets
from emdb_core.calibration.source_offsets import SourceOffsets
from emdb_core.calibration.tag_tracking import track_tags
from emdb_core.ingest import layout
from emdb_core.io.em_log import read_em_log
from emdb_core.io.errors import InputFileError
from emdb_core.io.studio import read_studio_cameras
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.sync.resample import resample_to_frames

REGISTRATION_KEYS = ("poses_root", "poses_body", "trans")


def read_registration(path: Path, n_frames: int) -> dict[str, np.ndarray]:
    """Studio SMPL registration of the calibration sequence: poses_root (T, 3), poses_body (T, 69),
    trans (T, 3), checked against the recording's frame count."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            reg = {k: np.asarray(npz[k], dtype=np.float64) for k in REGISTRATION_KEYS}
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except KeyError as exc:
        raise InputFileError(path, "missing array", str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - numpy's zip and format readers fail in many ways on a bad file
        raise InputFileError(path, f"cannot read registration ({type(exc).__name__}: {exc})") from None
    for key, width in zip(REGISTRATION_KEYS, (3, 69, 3)):
        if reg[key].shape != (n_frames, width) or not np.all(np.isfinite(reg[key])):
            raise InputFileError(path, f"expected finite ({n_frames}, {width}), got {reg[key].shape}", key)
    return reg


def calibrate_skin_offsets(folder: Path, cameras_json: Path, sensors: BodySensors, betas: np.ndarray,
                           rig: SourceOffsets, single_view_weight: float = 0.1) -> SkinOffsets:
    """Offsets from the calibration folder; frames whose source tag only one camera saw weigh
    ``single_view_weight``."""
    meta = read_recording_meta(folder)
    n = int(meta["n_frames"])
    cams = read_studio_cameras(cameras_json)
    log = read_em_log(folder / layout.EM_LOG)
    if log.sensor_names != sensors.names:
        raise InputFileError(folder / layout.EM_LOG, f"sensors {log.sensor_names} differ from the placement "
                                                    f"{sensors.names}", "sensor_names")
    track = track_tags(folder / "source_tag", cams, n, [int(meta["source_tag_id"])], float(meta["tag_size_m"]))
    em = resample_to_frames(
        log, float(meta["em_time_of_frame0_s"]), frame_times(meta), max_gap_s=1.5 / float(meta["fps"])
    )
    p_w, R_w = em_to_world(rig.source_pose(track.T_world_tag[:, 0]), em.p, em.R)
    reg = read_registration(folder / "registration.npz", n)
    weights = np.where(track.views[:, 0] >= 2, 1.0, single_view_weight)
    return solve_skin_offsets(sensors, reg["poses_root"], reg["poses_body"], reg["trans"], betas, p_w, R_w, weights)
