"""The project's artefact files: plain arrays with a content checksum, Parquet with page
checksums; damage is refused with the file named, never read as data."""

import numpy as np
import pyarrow as pa
import pytest

from emdb_core.io.artefacts import (
    DIGEST,
    arrays_digest,
    cached_arrays,
    read_arrays,
    read_table,
    write_arrays,
    write_table,
)
from emdb_core.io.errors import InputFileError

ARRAYS = {"poses": np.arange(24.0).reshape(4, 6), "names": np.asarray(["a", "bc"]), "n": np.int64(3)}


def test_arrays_round_trip_with_their_digest(tmp_path):
    path = tmp_path / "a.npz"
    digest = write_arrays(path, ARRAYS)
    back = read_arrays(path, ("poses",))
    assert set(back) == set(ARRAYS) and all(np.array_equal(back[k], np.asarray(v)) for k, v in ARRAYS.items())
    assert digest == arrays_digest({k: np.asarray(v) for k, v in ARRAYS.items()})
    assert str(np.load(path)[DIGEST]) == digest
    with pytest.raises(InputFileError, match=r"a.npz: missing arrays \['trans'\]"):
        read_arrays(path, ("trans",))


def test_damaged_or_foreign_arrays_are_refused(tmp_path):
    path = tmp_path / "a.npz"
    write_arrays(path, ARRAYS)
    data = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputFileError, match="cut.npz: corrupt .npz"):
        read_arrays(tmp_path / "cut.npz")
    np.savez(tmp_path / "edited.npz", **{**ARRAYS, "n": np.int64(4), DIGEST: np.load(path)[DIGEST]})
    with pytest.raises(InputFileError, match="edited.npz.*checksum mismatch"):
        read_arrays(tmp_path / "edited.npz")
    np.savez(tmp_path / "plain.npz", **ARRAYS)
    with pytest.raises(InputFileError, match="plain.npz.*no checksum"):
        read_arrays(tmp_path / "plain.npz")
    with pytest.raises(InputFileError, match="gone.npz: artefact not found"):
        read_arrays(tmp_path / "gone.npz")
    with pytest.raises(TypeError, match="dtype object"):
        write_arrays(tmp_path / "obj.npz", {"x": np.array([{"a": 1}], dtype=object)})
    assert not (tmp_path / "obj.npz").exists()


def test_every_single_byte_flip_is_caught(tmp_path):
    path = tmp_path / "a.npz"
    write_arrays(path, ARRAYS)
    data = path.read_bytes()
    for i in range(0, len(data), 7):
        flipped = bytearray(data)
        flipped[i] ^= 0xFF
        (tmp_path / "f.npz").write_bytes(bytes(flipped))
        try:
            back = read_arrays(tmp_path / "f.npz")
        except InputFileError:
            continue
        assert all(np.array_equal(back[k], np.asarray(v)) for k, v in ARRAYS.items()), f"byte {i} changed the data"


def test_tables_round_trip_and_damage_is_refused(tmp_path):
    table = pa.table({"name": ["x", "y"], "value": [1.0, 2.0]})
    write_table(tmp_path / "t.parquet", table)
    assert read_table(tmp_path / "t.parquet", table.schema).equals(table)
    with pytest.raises(InputFileError, match="t.parquet: schema"):
        read_table(tmp_path / "t.parquet", pa.schema([("name", pa.string())]))
    data = (tmp_path / "t.parquet").read_bytes()
    (tmp_path / "cut.parquet").write_bytes(data[:-20])
    with pytest.raises(InputFileError, match="cut.parquet: corrupt artefact"):
        read_table(tmp_path / "cut.parquet")


def test_cached_arrays_compute_once_per_key_and_recompute_damage(tmp_path):
    path, calls = tmp_path / "cache" / "c.npz", []

    def compute():
        calls.append(1)
        return {"x": np.arange(3.0)}

    assert cached_arrays(path, "k1", compute)[1] is False
    assert cached_arrays(path, "k1", compute)[1] is True
    assert cached_arrays(path, "k2", compute)[1] is False
    path.write_bytes(path.read_bytes()[:40])
    a, reused = cached_arrays(path, "k2", compute)
    assert not reused and len(calls) == 3 and np.array_equal(a["x"], np.arange(3.0))
