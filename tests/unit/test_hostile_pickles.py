"""Release pickles from strangers: a pickle made only of the admitted globals can neither corrupt
memory (a dtype whose stated fields hold object pointers) nor make the reader allocate what its
bytes do not hold (an array declared with a million frames); pickles built at random from those
globals (dtype names, byte orders, fields, flags, item sizes, shapes, data lengths) end in the
reader's one-line error or in plain arrays no larger than the file, within 5 s."""

from __future__ import annotations

import pickle
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy._core.multiarray import _reconstruct, scalar

from emdb_core.io.emdb_pickle import PLAIN_KINDS, read_emdb_pickle
from emdb_core.io.errors import InputFileError


class _Reduce:
    """Pickles as ``func(*args)`` followed by ``__setstate__(state)`` where a state is given."""

    def __init__(self, func, args, state=None):
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        return (self.func, self.args) if self.state is None else (self.func, self.args, self.state)


def _dtype(name, state=None) -> _Reduce:
    return _Reduce(np.dtype, (name, False, True), state)


def _array(shape, dtype, data, declared=(0,)) -> _Reduce:
    return _Reduce(_reconstruct, (np.ndarray, declared, b"b"), (1, shape, dtype, False, data))


OBJECT = _dtype("O8", (3, "|", None, None, None, -1, -1, 63))
POINTER_FIELD = _dtype("V8", (3, "|", None, ("a",), {"a": (OBJECT, 0)}, 8, 1, 0))  # flags say "no objects"


def _release(tmp_path: Path, trans) -> Path:
    folder = tmp_path / "P9" / "00_x"
    folder.mkdir(parents=True)
    path = folder / "P9_00_x_data.pkl"
    path.write_bytes(pickle.dumps({"name": "00_x", "n_frames": 4, "smpl": {"trans": trans}}, protocol=4))
    return path


def test_a_pointer_field_is_refused_and_the_viewer_exits_in_one_line(tmp_path):
    """The pickle that crashed ``emdb-view`` with a segmentation fault (numpy built the stated
    object field over raw bytes) now ends in exit code 2 and one line naming the file."""
    path = _release(tmp_path, _array((4,), POINTER_FIELD, b"\x41" * 32))
    with pytest.raises(InputFileError, match="not a plain numeric"):
        read_emdb_pickle(path)
    out = subprocess.run([str(Path(sys.executable).with_name("emdb-view")), str(path.parent)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out
    assert str(path) in out.stderr and "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("make", [
    lambda: _Reduce(_reconstruct, (np.ndarray, (10 ** 6, 72), b"b")),  # declared, never filled
    lambda: _array((10 ** 6, 72), _dtype("f4", (3, "<", None, None, None, -1, -1, 0)), b"\0" * 16),
    lambda: _array((2 ** 62, 2 ** 62), _dtype("f8"), b""),
    lambda: _array((0,), _dtype("U", (3, "<", None, None, None, 0, 4, 8)), b""),  # zero-size items
    lambda: _Reduce(scalar, (_dtype("f8"), b"\0" * 4)),
])
def test_declared_sizes_are_held_to_the_bytes_present(tmp_path, make):
    path = _release(tmp_path, make())
    tracemalloc.start()
    t0 = time.perf_counter()
    with pytest.raises(InputFileError, match=str(path)):
        read_emdb_pickle(path)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert time.perf_counter() - t0 < 1.0 and peak < 1 << 20


def test_plain_arrays_still_load_in_either_byte_order_and_layout(tmp_path):
    a = np.arange(12.0).reshape(3, 4)
    for x in (a, a.astype(">f4"), np.asfortranarray(a), np.array(["ab", "c"]), np.array([True, False]),
              np.float32(2.5), np.int64(-3)):
        path = tmp_path / "x.pkl"
        path.write_bytes(pickle.dumps({"x": x}, protocol=2))
        y = read_emdb_pickle(path)["x"]
        assert type(y) is type(x) and y.dtype == x.dtype and np.array_equal(y, x)
        if isinstance(y, np.ndarray):
            assert y.flags.writeable and y.flags.owndata


names = st.sampled_from(["f4", "f8", "<i8", "u1", "b1", "c16", "U", "S", "O", "O8", "V8", "M8", "m8",
                         "(2,)f4", "f4,O", "U3", "S2"])
dtype_states = st.one_of(
    st.none(),
    st.tuples(st.just(3), st.sampled_from(["<", ">", "|", "=", "?"]),
              st.one_of(st.none(), st.tuples(st.just(OBJECT), st.tuples(st.integers(0, 3)))),
              st.one_of(st.none(), st.just(("a",))), st.one_of(st.none(), st.just({"a": (OBJECT, 0)})),
              st.integers(-2, 64), st.integers(-1, 16), st.integers(0, 255)),
    st.tuples(st.integers(0, 5)),
)
dtypes = st.builds(_dtype, names, dtype_states)
shapes = st.lists(st.integers(-1, 10 ** 9), max_size=3).map(tuple)
arrays = st.builds(_array, st.one_of(shapes, st.just((4,))), dtypes,
                   st.one_of(st.binary(max_size=64), st.just([1, 2]), st.just("x" * 8)), shapes)
values = st.recursive(st.one_of(arrays, st.builds(lambda d, b: _Reduce(scalar, (d, b)), dtypes, st.binary(max_size=16)),
                                st.integers(), st.text(max_size=8)),
                      lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=4), inner,
                                                                                           max_size=3)),
                      max_leaves=6)


@settings(max_examples=150, deadline=5000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(value=values)
def test_pickles_from_the_admitted_globals_read_or_fail_in_one_line(tmp_path, value):
    path = tmp_path / "data.pkl"
    path.write_bytes(pickle.dumps({"x": value}, protocol=4))
    tracemalloc.start()
    try:
        data = read_emdb_pickle(path)
    except InputFileError as exc:
        assert str(path) in str(exc)
        return
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < 10 * path.stat().st_size + (1 << 20)

    def leaves(v):
        if isinstance(v, dict):
            v = list(v.values())
        if isinstance(v, list):
            for x in v:
                yield from leaves(x)
        else:
            yield v
    for leaf in leaves(data):
        assert isinstance(leaf, (int, str)) or leaf.dtype.kind in PLAIN_KINDS
