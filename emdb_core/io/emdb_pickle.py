"""The EMDB release pickle (``P{k}_{seq}_data.pkl``): writer and a restricted reader.

The reader only admits builtins and numpy array reconstruction, so a malicious pickle cannot run
code. numpy's own reconstruction trusts what a pickle states (a dtype's fields and flags, an
array's declared shape), so the reader never hands it a pickle's state: arrays are rebuilt here from
plain dtypes only (bool, integer, float, complex, bytes, str: no object pointers, no structure) and
from the bytes present, whose size must match the declared shape. Keys, dtypes and shapes follow
``docs/formats.md``.
"""

from __future__ import annotations

import _compat_pickle
import io
import math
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


PLAIN_KINDS = "biufcSU"  # bool, signed, unsigned, float, complex, bytes, str
MAX_DIMS = 32


class _PickledDType:
    """``numpy.dtype(name, align, copy)`` as a pickle states it, with its ``__setstate__`` state;
    :meth:`dtype` builds the real one for plain kinds only."""

    def __init__(self, name: Any, *_: Any) -> None:
        self.name, self.state = name, None

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def dtype(self) -> np.dtype:
        if not isinstance(self.name, str):
            raise pickle.UnpicklingError(f"dtype name {type(self.name).__name__} is not a string")
        base = np.dtype(self.name)
        if base.kind not in PLAIN_KINDS:
            raise pickle.UnpicklingError(f"dtype {self.name!r} is not a plain numeric, boolean or string type")
        if self.state is None:
            return base
        st = self.state
        if not isinstance(st, tuple) or len(st) not in (8, 9) or any(x is not None for x in st[2:5]):
            raise pickle.UnpicklingError(f"dtype {self.name!r}: only plain dtypes (no fields, no sub-array)")
        order = st[1] if st[1] in ("<", ">") else "="
        if base.kind in "SU":
            size = st[5]
            if not isinstance(size, int) or size <= 0 or size % base.alignment:
                raise pickle.UnpicklingError(f"dtype {self.name!r}: item size {size!r}")
            return np.dtype(f"{order}{base.kind}{size // base.alignment}")
        return base.newbyteorder(order)


def _pickled_scalar(dtype: Any, data: Any) -> np.generic:
    """``numpy.*.scalar(dtype, bytes)``: one plain value from exactly its item's bytes."""
    return _plain_array(_dtype_of(dtype), (), data)[()]


def _dtype_of(value: Any) -> np.dtype:
    if not isinstance(value, _PickledDType):
        raise pickle.UnpicklingError(f"expected a dtype, got {type(value).__name__}")
    return value.dtype()


def _plain_array(dtype: np.dtype, shape: Any, data: Any, fortran: bool = False) -> np.ndarray:
    """An owned array of ``dtype`` and ``shape`` from ``data``, whose size must be the shape's."""
    if isinstance(data, str):  # Python 2 pickles read with latin1 give their bytes as str
        data = data.encode("latin1")
    if not isinstance(data, (bytes, bytearray)):
        raise pickle.UnpicklingError(f"array data is {type(data).__name__}, not bytes")
    if (not isinstance(shape, tuple) or len(shape) > MAX_DIMS
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        raise pickle.UnpicklingError(f"array shape {shape!r} is not a tuple of sizes")
    if dtype.itemsize == 0 or math.prod(shape) * dtype.itemsize != len(data):
        raise pickle.UnpicklingError(f"array of shape {shape} and dtype {dtype} needs "
                                     f"{math.prod(shape) * dtype.itemsize} bytes, the pickle holds {len(data)}")
    return np.frombuffer(data, dtype).reshape(shape, order="F" if fortran else "C").copy(order="K")


class _PickledArray:
    """An ndarray as a pickle rebuilds it (``_reconstruct`` then ``__setstate__``); the real array,
    :attr:`value`, comes from :func:`_plain_array`."""

    def __init__(self, *_: Any) -> None:
        self.value: np.ndarray | None = None

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise pickle.UnpicklingError("array state is not (version, shape, dtype, fortran, data)")
        shape, dtype, fortran, data = state[-4:]
        self.value = _plain_array(_dtype_of(dtype), shape, data, bool(fortran))


def _pickled_reconstruct(cls: Any, *_: Any) -> _PickledArray:
    if cls is not _PickledArray:
        raise pickle.UnpicklingError(f"only ndarray is rebuilt, not {getattr(cls, '__name__', cls)!r}")
    return _PickledArray()


_NUMPY_STAND_INS: dict[str, Any] = {"ndarray": _PickledArray, "dtype": _PickledDType,
                                    "_reconstruct": _pickled_reconstruct, "scalar": _pickled_scalar}


def resolve_arrays(value: Any, seen: set[int] | None = None) -> Any:
    """``value`` with each pickled array replaced by its array, through dicts, lists, tuples and the
    attributes of admitted objects (containers changed in place; cycles followed once)."""
    seen = set() if seen is None else seen
    if isinstance(value, _PickledArray):
        if value.value is None:
            raise pickle.UnpicklingError("an array was declared but never given its data")
        return value.value
    if isinstance(value, _PickledDType):
        return value.dtype()
    if id(value) in seen or isinstance(value, (str, bytes, int, float, np.ndarray, np.generic)):
        return value
    seen.add(id(value))
    if isinstance(value, tuple):
        return type(value)(resolve_arrays(v, seen) for v in value)
    if isinstance(value, list):
        value[:] = [resolve_arrays(v, seen) for v in value]
    elif isinstance(value, dict):
        for key in list(value):
            value[key] = resolve_arrays(value[key], seen)
    elif hasattr(value, "__dict__"):
        for key, v in list(vars(value).items()):
            setattr(value, key, resolve_arrays(v, seen))
    return value


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only the globals in :attr:`allowed` (numpy arrays and builtins):
    any other class or function, ``os.system`` say, is refused before it can be called. numpy's
    array, dtype and scalar reconstruction are stood in for by this module's (plain dtypes, data
    sized by the bytes present); :meth:`load` returns real arrays."""

    allowed: frozenset[tuple[str, str]] = frozenset(_ALLOWED)

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 pickles (SMPL's) name builtins and copyreg as Python 2 did: check their new names
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if (module, name) not in self.allowed:
            raise pickle.UnpicklingError(f"global '{module}.{name}' is not allowed")
        if module.split(".")[0] == "numpy":
            return _NUMPY_STAND_INS[name]
        return super().find_class(module, name)

    def load(self) -> Any:
        return resolve_arrays(super().load())


EMDB_FPS = 30.0  # EMDB's frame rate (the phone's), which the release's pickles do not state
RELEASE_PICKLES = "*/*/*_data.pkl"  # a release root's pickles: SUBJECT/SEQUENCE/SUBJECT_SEQUENCE_data.pkl


def pickle_name(name: str) -> str:
    """The file name of the release pickle of sequence ``name`` (``{subject}_{sequence}``)."""
    return f"{name}_data.pkl"


def release_pickle(folder: Path) -> Path:
    """The release pickle of the sequence folder ``ROOT/{subject}/{sequence}``."""
    return folder / pickle_name(f"{folder.parent.name}_{folder.name}")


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
