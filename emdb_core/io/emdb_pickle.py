"""The EMDB release pickle (``P{k}_{seq}_data.pkl``): writer and a restricted reader.

The reader only admits builtins and numpy array reconstruction, so a malicious pickle cannot run
code. Keys, dtypes and shapes follow ``docs/formats.md``.
"""

from __future__ import annotations

import _compat_pickle
import io
import os
import pickle
import pickletools
from pathlib import Path
from typing import Any

import numpy as np

from emdb_core.atomic import atomic_write
from emdb_core.io.errors import InputFileError

MEMO_OPCODES = {"PUT", "BINPUT", "LONG_BINPUT", "GET", "BINGET", "LONG_BINGET"}
F32 = np.float32  # the dtype of every float array in a release record

_ALLOWED = {
    ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"), ("builtins", "bool"), ("builtins", "int"), ("builtins", "float"),
    ("builtins", "str"), ("builtins", "dict"), ("builtins", "list"), ("builtins", "tuple"),
    ("collections", "OrderedDict"), ("_codecs", "encode"),
}


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only the globals in :attr:`allowed` (numpy arrays and builtins):
    any other class or function, ``os.system`` say, is refused before it can be called."""

    allowed: frozenset[tuple[str, str]] = frozenset(_ALLOWED)

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 pickles (SMPL's) name builtins and copyreg as Python 2 did: check their new names
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if (module, name) not in self.allowed:
            raise pickle.UnpicklingError(f"global '{module}.{name}' is not allowed")
        return super().find_class(module, name)


def write_emdb_pickle(path: str | os.PathLike, data: dict[str, Any]) -> None:
    atomic_write(path, lambda fh: pickle.dump(data, fh, protocol=4))


def read_restricted_pickle(path: str | os.PathLike) -> Any:
    """Load a pickle allowing only numpy/builtin types (EMDB releases, HybrIK outputs)."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "file not found")
    try:
        data = path.read_bytes()
        _check_memo_indices(data)
        return RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()
    except Exception as exc:  # noqa: BLE001 - the unpickler raises many kinds of error on bad bytes
        raise InputFileError(path, f"cannot load pickle ({type(exc).__name__}: {exc})") from None


def _check_memo_indices(data: bytes) -> None:
    """Refuse a memo index larger than the pickle itself: a pickle of n bytes stores fewer than n
    objects, and the C unpickler sizes its memo table by the largest index it is given (a corrupt
    4-byte index asks for gigabytes and minutes). Scans the opcodes without running them."""
    for op, arg, pos in pickletools.genops(data):
        if op.name in MEMO_OPCODES and int(arg) > len(data):
            raise pickle.UnpicklingError(f"memo index {arg} at byte {pos} exceeds the pickle's {len(data)} bytes")


def read_emdb_pickle(path: str | os.PathLike) -> dict[str, Any]:
    """Load an EMDB pickle (restricted to numpy/builtin types) and check it is a dict."""
    data = read_restricted_pickle(path)
    if not isinstance(data, dict):
        raise InputFileError(Path(path), "expected a dict")
    return data


def emdb_record(name: str, gender: str, poses_root: np.ndarray, poses_body: np.ndarray, trans: np.ndarray,
                betas: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray, width: int, height: int,
                kp2d: np.ndarray, good_frames_mask: np.ndarray, bboxes: np.ndarray,
                emdb1: bool = False, emdb2: bool = False) -> dict[str, Any]:
    """Assemble the release dict with the documented keys, dtypes and shapes; every float array is
    float32 as in the published EMDB (WHAM's EMDB-2 script subtracts float32 predictions from
    ``smpl.trans`` and fails on float64)."""
    n = len(poses_root)
    invalid = np.nonzero(~good_frames_mask | (bboxes[:, 2] <= bboxes[:, 0]) | (bboxes[:, 3] <= bboxes[:, 1]))[0]
    return {
        "gender": gender, "name": name, "emdb1": bool(emdb1), "emdb2": bool(emdb2), "n_frames": int(n),
        "good_frames_mask": good_frames_mask.astype(bool),
        "camera": {"intrinsics": K.astype(F32), "extrinsics": T_cam_world.astype(F32),
                   "width": int(width), "height": int(height)},
        "smpl": {"poses_root": poses_root.astype(F32), "poses_body": poses_body.astype(F32),
                 "trans": trans.astype(F32), "betas": betas.astype(F32)},
        "kp2d": kp2d.astype(F32),
        "bboxes": {"bboxes": bboxes.astype(F32), "invalid_idxs": invalid.astype(np.int64)},
    }
