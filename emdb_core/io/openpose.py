"""OpenPose BODY_25 JSON folders: one ``{frame:012d}_keypoints.json`` per frame,
``{"people": [{"pose_keypoints_2d": [x0, y0, c0, ...]}]}`` (pixels; undetected = 0, 0, 0)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from emdb_core.atomic import atomic_write_bytes
from emdb_core.io.errors import InputFileError

NUM_KEYPOINTS = 25


def frame_name(frame: int) -> str:
    return f"{frame:012d}_keypoints.json"


def write_openpose_frame(folder: str | os.PathLike, frame: int, people: list[np.ndarray]) -> None:
    """Write one frame; ``people`` is a list of (25, 3) arrays (x, y, confidence)."""
    doc = {"version": 1.3, "people": [{"person_id": [-1], "pose_keypoints_2d": np.round(p, 3).ravel().tolist()}
                                      for p in people]}
    atomic_write_bytes(Path(folder) / frame_name(frame), json.dumps(doc).encode())


def read_openpose_frame(path: str | os.PathLike) -> list[np.ndarray]:
    """Read one frame file as a list of (25, 3) arrays, validating the schema."""
    path = Path(path)
    try:
        doc = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except Exception as exc:  # noqa: BLE001 - decoding and JSON parsing fail in several ways on a bad file
        raise InputFileError(path, f"invalid JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("people"), list):
        raise InputFileError(path, "expected an object with a 'people' list", "people")
    out = []
    for i, person in enumerate(doc["people"]):
        kp = person.get("pose_keypoints_2d") if isinstance(person, dict) else None
        try:
            arr = np.asarray(kp, dtype=np.float64)
        except Exception:  # noqa: BLE001 - any non-numeric keypoint list is the same bad input
            arr = np.zeros(0)
        if arr.shape != (NUM_KEYPOINTS * 3,) or not np.all(np.isfinite(arr)):
            raise InputFileError(path, f"expected {NUM_KEYPOINTS * 3} finite numbers", f"people[{i}].pose_keypoints_2d")
        arr = arr.reshape(NUM_KEYPOINTS, 3)
        if arr[:, 2].min() < 0 or arr[:, 2].max() > 1:
            raise InputFileError(path, "confidence outside [0, 1]", f"people[{i}].pose_keypoints_2d")
        out.append(arr)
    return out


def read_openpose_folder(folder: str | os.PathLike, n_frames: int) -> list[list[np.ndarray]]:
    """Read frames 0..n_frames-1 (a missing file means no detection in that frame)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputFileError(folder, "keypoint folder not found")
    return [read_openpose_frame(folder / frame_name(i)) if (folder / frame_name(i)).exists() else []
            for i in range(n_frames)]
