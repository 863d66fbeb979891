"""Reading and writing body-model files in SMPL's layout, without chumpy.

Original SMPL ``.pkl`` files were pickled under Python 2 and hold ``chumpy`` objects, and chumpy
does not import on Python 3.11 with numpy 2. :class:`ChumpyFreeUnpickler` maps every chumpy class to
a small stand-in whose pickled state yields the plain numpy array it wrapped, so real SMPL pickles
load with no conversion step. ``.npz`` files with the same keys load too.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse

from emdb_core.atomic import atomic_write
from emdb_core.io.emdb_pickle import RestrictedUnpickler

REQUIRED_KEYS = ("v_template", "f", "J_regressor", "weights", "posedirs", "shapedirs", "kintree_table")


class ModelFileError(ValueError):
    """A body-model file is missing, unreadable or lacks SMPL's keys/shapes (message names the file)."""


class _ChumpyStandIn:
    """Receives a chumpy object's pickled state; :func:`_plain` turns it into an ndarray."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state


def _plain(value: Any) -> Any:
    """Recursively replace chumpy stand-ins by their numpy values."""
    if isinstance(value, _ChumpyStandIn):
        state = value.state
        if isinstance(state, dict):
            if "x" in state:
                return np.asarray(_plain(state["x"]))
            for key in ("a", "r"):
                if key in state:
                    return np.asarray(_plain(state[key]))
        raise ModelFileError(f"unsupported chumpy object state {type(state).__name__}")
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


class ChumpyFreeUnpickler(RestrictedUnpickler):
    """Restricted unpickler for SMPL files that never imports chumpy: chumpy's classes become
    :class:`_ChumpyStandIn`; beyond numpy and builtins only SciPy's sparse matrices (the
    ``J_regressor``) and Python 2's object reconstruction are admitted, so a model file cannot run
    code."""

    allowed = RestrictedUnpickler.allowed | {
        ("scipy.sparse.csc", "csc_matrix"), ("scipy.sparse._csc", "csc_matrix"), ("scipy.sparse.csr", "csr_matrix"),
        ("scipy.sparse._csr", "csr_matrix"), ("copyreg", "_reconstructor"), ("builtins", "object"),
        ("builtins", "set"), ("builtins", "frozenset")}

    def find_class(self, module: str, name: str) -> Any:
        if module.split(".")[0] == "chumpy":
            return _ChumpyStandIn
        return super().find_class(module, name)


def load_model_dict(path: str | os.PathLike) -> dict[str, Any]:
    """Load an SMPL-layout model (``.pkl`` with or without chumpy, or ``.npz``) as plain arrays."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: body-model file not found")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as npz:
                data = {k: npz[k] for k in npz.files}
        else:
            with open(path, "rb") as fh:
                data = _plain(ChumpyFreeUnpickler(fh, encoding="latin1").load())
    except ModelFileError as exc:
        raise ModelFileError(f"{path}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - any decoding failure is a bad file
        raise ModelFileError(f"{path}: cannot read body model ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict):
        raise ModelFileError(f"{path}: expected a dict of arrays, got {type(data).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise ModelFileError(f"{path}: missing SMPL keys {missing}")
    _check_shapes(path, data)
    return data


def _check_shapes(path: Path, data: dict[str, Any]) -> None:
    n_v = np.asarray(data["v_template"]).shape[0]
    expect = {
        "v_template": (n_v, 3),
        "weights": (n_v, 24),
        "J_regressor": (24, n_v),
        "kintree_table": (2, 24),
    }
    for key, shape in expect.items():
        got = data[key].shape
        if tuple(got) != shape:
            raise ModelFileError(f"{path}: field '{key}' has shape {tuple(got)}, expected {shape}")
    if data["shapedirs"].shape[:2] != (n_v, 3) or data["posedirs"].shape[:2] != (n_v, 3):
        raise ModelFileError(f"{path}: shapedirs/posedirs must start with ({n_v}, 3)")
    if not np.all(np.isfinite(np.asarray(data["v_template"]))):
        raise ModelFileError(f"{path}: field 'v_template' holds NaN or inf")


def write_model_pkl(path: str | os.PathLike, data: dict[str, Any]) -> None:
    """Write an SMPL-layout model dict as a plain pickle (J_regressor as scipy CSC), atomically."""
    data = dict(data)
    J = data["J_regressor"]
    data["J_regressor"] = scipy.sparse.csc_matrix(J if scipy.sparse.issparse(J) else np.asarray(J))
    atomic_write(path, lambda fh: pickle.dump(data, fh, protocol=2))

