"""Per-sequence predictions of a pose estimation method, for the baseline and global evaluations.

Project format, one ``.npz`` per method and sequence: ``{root}/{method}/{subject}/{sequence}.npz``
with ``poses_root`` (T, 3) and ``poses_body`` (T, 69) axis-angle [rad], ``trans`` (T, 3) [m],
``betas`` (10,) or (T, 10), ``frame`` ("camera": per-frame camera coordinates, the EMDB1 protocol;
"world": any world frame, the EMDB2 protocol) and optionally ``gender`` (default "neutral").
T must equal the sequence's frame count.

HybrIK layout read by the public EMDB evaluation code: ``{root}/{subject}/{sequence}/hybrIK-out/
*.pkl``, one pickle per frame in sorted order with ``pred_theta_mats`` (24 rotation matrices, any
shape holding 24·9 values), ``pred_shape`` (1, 10) and ``transl`` (1, 3); camera frame, neutral model.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from emdb_core.atomic import atomic_savez
from emdb_core.body.sequence import SmplSequence
from emdb_core.geometry.rotations import matrix_to_aa
from emdb_core.io.artefacts import load_npz
from emdb_core.io.emdb_pickle import read_restricted_pickle
from emdb_core.io.errors import InputFileError

HYBRIK = "HybrIK"
HYBRIK_FOLDER = "hybrIK-out"
FRAMES = ("camera", "world")


def prediction_path(root: Path, method: str, subject: str, sequence: str) -> Path:
    return root / method / subject / f"{sequence}.npz"


def write_prediction(path: str | os.PathLike, seq: SmplSequence) -> None:
    """Atomically write ``seq`` in the project format."""
    atomic_savez(path, **seq.arrays())


def read_prediction(path: str | os.PathLike, n_frames: int | None = None) -> SmplSequence:
    """Read and check one project-format prediction file."""
    path = Path(path)
    a = load_npz(path, ("betas", "frame", "poses_body", "poses_root", "trans"))
    frame = str(a["frame"])
    if frame not in FRAMES:
        raise InputFileError(path, f"frame must be one of {FRAMES}, got {frame!r}", "frame")
    return _checked(path, a["poses_root"], a["poses_body"], a["trans"], a["betas"], str(a.get("gender", "neutral")),
                    frame, n_frames)


def _checked(path: Path, poses_root, poses_body, trans, betas, gender: str, frame: str,
             n_frames: int | None) -> SmplSequence:
    try:
        seq = SmplSequence(poses_root, poses_body, trans, betas, gender, frame)
    except ValueError as exc:
        raise InputFileError(path, str(exc)) from None
    if not seq.finite():
        raise InputFileError(path, "non-finite SMPL parameters")
    if n_frames is not None and seq.n_frames != n_frames:
        raise InputFileError(path, f"{seq.n_frames} frames, the sequence has {n_frames}")
    return seq


def read_hybrik(folder: str | os.PathLike, n_frames: int | None = None) -> SmplSequence:
    """Read a ``hybrIK-out`` folder of per-frame pickles (restricted unpickling)."""
    folder = Path(folder)
    files = sorted(folder.glob("*.pkl"))
    if not files:
        raise InputFileError(folder, "no HybrIK *.pkl files")
    rots, betas, trans = [], [], []
    for f in files:
        d = read_restricted_pickle(f)
        try:
            rots.append(np.asarray(d["pred_theta_mats"], np.float64).reshape(24, 3, 3))
            betas.append(np.asarray(d["pred_shape"], np.float64).reshape(10))
            trans.append(np.asarray(d["transl"], np.float64).reshape(3))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputFileError(f, f"not a HybrIK frame ({type(exc).__name__}: {exc})") from None
    aa = matrix_to_aa(np.stack(rots)).reshape(len(files), 72)
    return _checked(folder, aa[:, :3], aa[:, 3:], np.stack(trans), np.stack(betas), "neutral", "camera", n_frames)


def available_methods(root: Path) -> list[str]:
    """Methods with predictions under ``root``: project-format folders, plus HybrIK if present."""
    if not root.is_dir():
        return []
    methods = sorted(p.name for p in root.iterdir() if p.is_dir() and any(p.glob("*/*.npz")))
    if any(root.glob(f"*/*/{HYBRIK_FOLDER}")):
        methods.append(HYBRIK)
    return methods


def load_method(root: Path, method: str, subject: str, sequence: str, n_frames: int) -> SmplSequence | None:
    """The method's prediction of one sequence, or None when it has none."""
    if method == HYBRIK:
        folder = root / subject / sequence / HYBRIK_FOLDER
        return read_hybrik(folder, n_frames) if folder.is_dir() else None
    path = prediction_path(root, method, subject, sequence)
    return read_prediction(path, n_frames) if path.is_file() else None
