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
from emdb_core.body.model import GENDERS
from emdb_core.body.sequence import SmplSequence
from emdb_core.geometry.rotations import matrix_to_aa
from emdb_core.io.artefacts import load_npz
from emdb_core.io.emdb_pickle import read_restricted_pickle
from emdb_core.io.errors import InputFileError, checked_array

HYBRIK = "HybrIK"
HYBRIK_FOLDER = "hybrIK-out"
FRAMES = ("camera", "world")


def prediction_path(root: Path, method: str, subject: str, sequence: str) -> Path:
    return root / method / subject / f"{sequence}.npz"


def write_prediction(path: str | os.PathLike, seq: SmplSequence) -> None:
    """Atomically write ``seq`` in the project format."""
    atomic_savez(path, **seq.arrays())


BETA_LIMIT = 10.0  # |β| [SD]: SMPL's shape space is a PCA in units of standard deviations; 10 SD is no human body
TRANS_LIMIT_M = 3000.0  # |trans| [m]: 10 minutes at a runner's 5 m/s, longer than any EMDB sequence lasts
ORTHONORMAL_TOL = 1e-3  # |RᵀR - I| of a rotation matrix: HybrIK's are orthonormal to float32 rounding


def _choice(path: Path, a: dict, key: str, allowed: tuple[str, ...], default: str | None = None) -> str:
    """``a[key]`` as a string of ``allowed`` (``default`` where absent and one is given)."""
    if key not in a and default is not None:
        return default
    value = a.get(key)
    text = str(value.item() if isinstance(value, np.ndarray) and value.ndim == 0 else value)
    if text not in allowed:
        raise InputFileError(path, f"must be one of {allowed}, got {text[:40]!r}", key)
    return text


def read_prediction(path: str | os.PathLike, n_frames: int | None = None) -> SmplSequence:
    """Read and check one project-format prediction file: every field's type, shape and range."""
    path = Path(path)
    a = load_npz(path, ("betas", "frame", "poses_body", "poses_root", "trans"))
    frame, gender = _choice(path, a, "frame", FRAMES), _choice(path, a, "gender", GENDERS, "neutral")
    root = checked_array(path, a, "poses_root", (None, 3))
    body = checked_array(path, a, "poses_body", (len(root), 69))
    trans = checked_array(path, a, "trans", (len(root), 3))
    betas = checked_array(path, a, "betas", (len(root), 10) if np.ndim(a["betas"]) == 2 else (10,))
    _human(path, betas, trans, ("betas", "trans"))
    return _checked(path, root, body, trans, betas, gender, frame, n_frames)


def _human(path: Path, betas: np.ndarray, trans: np.ndarray, fields: tuple[str, str]) -> None:
    """β (..., 10) within :data:`BETA_LIMIT` and translations (..., 3) within :data:`TRANS_LIMIT_M`,
    else the error names ``fields`` (β's, the translation's)."""
    if np.abs(betas).max(initial=0.0) > BETA_LIMIT:
        raise InputFileError(path, f"|β| up to {np.abs(betas).max():.3g} SD, more than {BETA_LIMIT:g}", fields[0])
    far = float(np.linalg.norm(trans, axis=-1).max(initial=0.0))
    if far > TRANS_LIMIT_M:
        raise InputFileError(path, f"up to {far:.3g} m from the origin, more than {TRANS_LIMIT_M:g}", fields[1])


def _checked(path: Path, poses_root: np.ndarray, poses_body: np.ndarray, trans: np.ndarray, betas: np.ndarray,
             gender: str, frame: str, n_frames: int | None) -> SmplSequence:
    """The prediction, its length checked against the sequence's ``n_frames``."""
    if n_frames is not None and len(poses_root) != n_frames:
        raise InputFileError(path, f"{len(poses_root)} frames, the sequence has {n_frames}", "poses_root")
    return SmplSequence(poses_root, poses_body, trans, betas, gender, frame)


def _flat(path: Path, d: dict, key: str, n: int) -> np.ndarray:
    """``d[key]``, any shape holding ``n`` numbers (HybrIK keeps a batch axis), as checked (n,)."""
    if key not in d:
        raise InputFileError(path, "missing", key)
    try:
        value = np.asarray(d[key], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputFileError(path, "not a numeric array", key) from None
    return checked_array(path, {key: value}, key, (n,))


def read_hybrik_frame(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One HybrIK frame pickle (restricted unpickling): its 24 rotation matrices (24, 3, 3),
    checked orthonormal with a positive determinant, β (10,) and translation (3,) [m]."""
    path = Path(path)
    d = read_restricted_pickle(path)
    if not isinstance(d, dict):
        raise InputFileError(path, f"not a HybrIK frame (a {type(d).__name__}, expected a dict)")
    R = _flat(path, d, "pred_theta_mats", 24 * 9).reshape(24, 3, 3)
    gap = np.abs(np.einsum("jki,jkl->jil", R, R) - np.eye(3)).max()
    if gap > ORTHONORMAL_TOL or (np.linalg.det(R) <= 0).any():
        raise InputFileError(path, f"not rotation matrices (|RᵀR - I| up to {gap:.3g}, or a reflection)",
                             "pred_theta_mats")
    betas, trans = _flat(path, d, "pred_shape", 10), _flat(path, d, "transl", 3)
    _human(path, betas, trans, ("pred_shape", "transl"))
    return R, betas, trans


def read_hybrik(folder: str | os.PathLike, n_frames: int | None = None) -> SmplSequence:
    """Read a ``hybrIK-out`` folder of per-frame pickles (:func:`read_hybrik_frame`)."""
    folder = Path(folder)
    files = sorted(folder.glob("*.pkl"))
    if not files:
        raise InputFileError(folder, "no HybrIK *.pkl files")
    rots, betas, trans = zip(*(read_hybrik_frame(f) for f in files))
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
