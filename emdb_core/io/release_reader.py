"""Reading an EMDB release the way the public EMDB evaluation code does: find ``*/*/*_data.pkl``
under the root, keep a split by the pickle's own flag, and load ``{subject}_{sequence}_data.pkl``
from each sequence folder. Pickles load restricted to numpy/builtin types, and every record is
checked against ``docs/formats.md`` (the real EMDB release or ours)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from emdb_core.io.emdb_pickle import RELEASE_PICKLES, read_emdb_pickle, release_pickle
from emdb_core.io.errors import InputFileError

GENDERS = ("female", "male", "neutral")
SPLITS = ("emdb1", "emdb2")
# The largest magnitude a release's value can have and still mean something: a capture world of
# 10 km [m], two turns of a rotation vector [rad] (one is all it takes), 100 SD of shape, a
# million pixels. A finite float64 beyond these (1e308) overflows float32 and every sum after it.
MAX_M, MAX_RAD, MAX_BETA, MAX_PX = 1e4, 4 * np.pi, 100.0, 1e6


def check_record(path: Path, d: dict[str, Any]) -> None:
    """Raise :class:`InputFileError` unless ``d`` has the keys, types and shapes of ``docs/formats.md``."""
    def need(ok: bool, what: str) -> None:
        if not ok:
            raise InputFileError(path, what)

    missing = {"gender", "name", "emdb1", "emdb2", "n_frames", "good_frames_mask", "camera", "smpl", "kp2d",
               "bboxes"} - set(d)
    need(not missing, f"missing keys {sorted(missing)}")
    n = d["n_frames"]
    need(isinstance(n, int) and n > 0, f"n_frames must be a positive int, got {n!r}")
    need(d["gender"] in GENDERS, f"gender must be one of {GENDERS}, got {d['gender']!r}")
    need(isinstance(d["name"], str) and isinstance(d["emdb1"], bool) and isinstance(d["emdb2"], bool),
         "name must be a str, emdb1/emdb2 bools")
    arrays = {  # shape, and the dtype (bool) or the largest magnitude (floats)
        ("good_frames_mask",): ((n,), np.bool_),
        ("camera", "intrinsics"): ((3, 3), MAX_PX),
        ("camera", "extrinsics"): ((n, 4, 4), MAX_M),
        ("smpl", "poses_root"): ((n, 3), MAX_RAD),
        ("smpl", "poses_body"): ((n, 69), MAX_RAD),
        ("smpl", "trans"): ((n, 3), MAX_M),
        ("smpl", "betas"): ((10,), MAX_BETA),
        ("kp2d",): ((n, 24, 2), MAX_PX),
        ("bboxes", "bboxes"): ((n, 4), MAX_PX),
    }
    for keys, (shape, kind) in arrays.items():
        a = d
        for k in keys:
            need(isinstance(a, dict) and k in a, f"missing key {'.'.join(keys)}")
            a = a[k]
        name = ".".join(keys)
        need(isinstance(a, np.ndarray) and a.shape == shape, f"{name} must be an array {shape}, got "
                                                             f"{getattr(a, 'shape', type(a).__name__)}")
        if not isinstance(kind, float):
            need(a.dtype == kind, f"{name} must be {np.dtype(kind)}, got {a.dtype}")
        else:
            need(np.issubdtype(a.dtype, np.floating) and bool(np.all(np.isfinite(a))), f"{name} must be finite floats")
            largest = float(np.abs(a).max(initial=0.0))
            need(largest <= kind, f"{name} reaches {largest:.3g}, beyond {kind:.3g}, the most it can mean")
    need(isinstance(d["camera"].get("width"), int) and isinstance(d["camera"].get("height"), int),
         "camera.width/height must be ints")
    need(isinstance(d["bboxes"].get("invalid_idxs"), np.ndarray), "bboxes.invalid_idxs must be an array")


def sequence_roots(root: Path, split: str | None = None) -> list[Path]:
    """Sequence folders holding a ``*_data.pkl`` under ``root`` (sorted), those of ``split`` only if given."""
    if split is not None and split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    roots = []
    for pkl in sorted(root.glob(RELEASE_PICKLES)):
        if any(part.startswith(".") for part in pkl.relative_to(root).parts):
            continue  # as glob.glob, which the public code uses: hidden folders (in-flight writes) are not sequences
        if split is None or load_sequence(pkl.parent)[split]:
            roots.append(pkl.parent)
    return roots


def load_sequence(sequence_root: Path) -> dict[str, Any]:
    """The checked record ``{subject}_{sequence}_data.pkl`` of a sequence folder."""
    path = release_pickle(sequence_root)
    data = read_emdb_pickle(path)
    check_record(path, data)
    return data
