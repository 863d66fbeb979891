"""Property-based input hardening: every reader (the raw formats', and the predictions' and
recorded motions' that ``emdb-evaluate`` and ``emdb-simulate --motion`` take), fed a damaged copy
of a real simulated file (truncated, bytes flipped, garbage spliced in) or a JSON file with one
value replaced (wrong type, extreme or non-finite number, huge dimension, unicode), either reads it
or raises the project's :class:`InputFileError` naming the file, never another exception, and
leaves the original intact."""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emdb_core.body.sequence import SmplSequence
from emdb_core.evaluation.predictions import read_hybrik_frame, read_prediction, write_prediction
from emdb_core.geometry.rotations import random_rotation
from emdb_core.io.arkit_poses import read_arkit_poses
from emdb_core.io.artefacts import read_arrays, read_table, write_arrays, write_table
from emdb_core.io.audio import read_wav
from emdb_core.io.em_log import read_em_log
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.io.errors import InputFileError
from emdb_core.io.images import read_mask
from emdb_core.io.openpose import read_openpose_frame
from emdb_core.io.record3d import R3DReader
from emdb_core.io.studio import read_mesh, read_studio_cameras
from emdb_core.synthetic.recorded_motion import read_motion


def _r3d(path: Path) -> None:
    r3d = R3DReader(path)
    for i in (0, r3d.n_frames - 1):
        r3d.depth(i), r3d.confidence(i), r3d.rgb(i)
    r3d.T_cam_world()


# file name under the samples folder -> reader that opens it completely
READERS: dict[str, Callable[[Path], object]] = {
    "em.parquet": read_em_log,
    "phone.r3d": _r3d,
    "audio.wav": read_wav,
    "keypoints.json": read_openpose_frame,
    "mask.png": lambda p: read_mask(p, (120, 160)),
    "cameras.json": read_studio_cameras,
    "scan.ply": read_mesh,
    "data.pkl": read_emdb_pickle,
    "arkit_poses.json": read_arkit_poses,
    "artefact.npz": read_arrays,
    "artefact.parquet": read_table,
    "prediction.npz": read_prediction,
    "hybrik.pkl": read_hybrik_frame,
    "motion.npz": read_motion,
}
JSON_FILES = ["keypoints.json", "cameras.json", "arkit_poses.json"]


@pytest.fixture(scope="module")
def samples(sim) -> Path:
    """One valid file of each kind, from the session's simulated capture."""
    folder = Path(tempfile.mkdtemp(prefix="emdb-fuzz-"))
    seq, subject = sim.out / "P0" / "00_arm_rotations", sim.out / "P0"
    for name, src in [("em.parquet", seq / "em.parquet"), ("phone.r3d", seq / "phone.r3d"),
                      ("audio.wav", seq / "audio.wav"), ("keypoints.json", next((seq / "keypoints").glob("*.json"))),
                      ("mask.png", seq / "masks" / "00000.png"), ("cameras.json", subject / "studio" / "cameras.json"),
                      ("scan.ply", subject / "studio" / "scan.ply"),
                      ("data.pkl", sim.gt_out / "P0" / seq.name / f"P0_{seq.name}_data.pkl"),
                      ("arkit_poses.json", subject / "phone_tag" / "arkit_poses.json")]:
        shutil.copy(src, folder / name)
    write_arrays(folder / "artefact.npz", {"poses": np.arange(60.0).reshape(10, 6), "frame": np.asarray("world")})
    rng = np.random.default_rng(0)
    write_prediction(folder / "prediction.npz", SmplSequence(rng.normal(0, 0.3, (8, 3)), rng.normal(0, 0.3, (8, 69)),
                                                             rng.normal(0, 1, (8, 3)), rng.normal(0, 1, 10), "male",
                                                             "camera"))
    with open(folder / "hybrik.pkl", "wb") as fh:
        pickle.dump({"pred_theta_mats": random_rotation(rng, np.pi, 24).reshape(1, 24 * 9),
                     "pred_shape": rng.normal(0, 1, (1, 10)), "transl": np.array([[0.1, 0.2, 4.0]])}, fh)
    np.savez(folder / "motion.npz", poses=rng.normal(0, 0.3, (240, 156)),
             trans=np.cumsum(rng.normal(0, 0.002, (240, 3)), axis=0),  # a walk: about 0.2 m/s
             betas=rng.normal(0, 1, 16), gender=np.asarray("female"), mocap_framerate=np.asarray(60.0))
    import pyarrow as pa
    write_table(folder / "artefact.parquet", pa.table({"metric": ["mpjpe"] * 5, "value": np.arange(5.0)}))
    for name, read in READERS.items():
        read(folder / name)  # every sample is valid to begin with
    yield folder
    shutil.rmtree(folder)


def _outcome(read: Callable[[Path], object], path: Path) -> None:
    """Read ``path``: success and InputFileError naming the file pass, anything else fails."""
    try:
        read(path)
    except InputFileError as exc:
        assert exc.path == str(path) or str(path) in str(exc), f"error does not name the file: {exc}"


mutations = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0, 1)),
    st.tuples(st.just("flip"), st.lists(st.tuples(st.floats(0, 1), st.integers(1, 255)), min_size=1, max_size=8)),
    st.tuples(st.just("splice"), st.tuples(st.floats(0, 1), st.binary(min_size=1, max_size=64))),
)


def _mutate(data: bytes, mutation) -> bytes:
    kind, arg = mutation
    if kind == "truncate":
        return data[: int(arg * len(data))]
    if kind == "flip":
        out = bytearray(data)
        for where, mask in arg:
            out[min(int(where * len(out)), len(out) - 1)] ^= mask
        return bytes(out)
    where, blob = arg
    i = int(where * len(data))
    return data[:i] + blob + data[i:]


FUZZ = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.mark.parametrize("name", list(READERS))
@FUZZ
@given(mutation=mutations)
def test_damaged_bytes_end_in_an_input_error(samples, name, mutation):
    original = (samples / name).read_bytes()
    digest = hashlib.sha256(original).hexdigest()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_bytes(_mutate(original, mutation))
        _outcome(READERS[name], path)
    assert hashlib.sha256((samples / name).read_bytes()).hexdigest() == digest


odd_values = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**63), st.just(10**12),
                       st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20),
                       st.just("../../etc/passwd"), st.lists(st.integers(-5, 5), max_size=4), st.just({}),
                       st.just([[1e308] * 3] * 3))


def _leaves(doc, path=()):
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(doc, list) and doc:
        yield from _leaves(doc[0], (*path, 0))
        yield from _leaves(doc[-1], (*path, len(doc) - 1))
    yield path


def _replace(doc, path, value):
    if not path:
        return value
    doc = json.loads(json.dumps(doc))
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return doc


def _json_cases(samples: Path, name: str) -> tuple[object, list[tuple]]:
    if name == "r3d-metadata":
        with zipfile.ZipFile(samples / "phone.r3d") as z:
            doc = json.loads(z.read("metadata"))
    else:
        doc = json.loads((samples / name).read_text())
    return doc, list(_leaves(doc))


@pytest.mark.parametrize("name", [*JSON_FILES, "r3d-metadata"])
@FUZZ
@given(data=st.data())
def test_odd_json_values_end_in_an_input_error(samples, name, data):
    doc, leaves = _json_cases(samples, name)
    path_in_doc = data.draw(st.sampled_from(leaves))
    bad = _replace(doc, path_in_doc, data.draw(odd_values))
    with tempfile.TemporaryDirectory() as tmp:
        if name == "r3d-metadata":
            path = Path(tmp) / "phone.r3d"
            with zipfile.ZipFile(samples / "phone.r3d") as zin, zipfile.ZipFile(path, "w") as zout:
                for entry in zin.namelist():
                    zout.writestr(entry, json.dumps(bad) if entry == "metadata" else zin.read(entry))
            _outcome(_r3d, path)
        else:
            path = Path(tmp) / name
            path.write_text(json.dumps(bad, ensure_ascii=False), encoding="utf-8")
            _outcome(READERS[name], path)


@pytest.mark.parametrize("name", list(READERS))
def test_unicode_and_path_like_file_names(samples, name, tmp_path):
    folder = tmp_path / "ünï cödé ☃" / "..dots" / "-dash"
    folder.mkdir(parents=True)
    path = folder / f"x {name}"
    shutil.copy(samples / name, path)
    READERS[name](path)
    with pytest.raises(InputFileError, match="☃"):
        READERS[name](folder / f"missing {name}")


def test_a_corrupt_memo_index_is_refused_without_allocating_its_table(samples, tmp_path):
    """Found by the fuzz above (CI's derandomised examples): six bytes spliced into a release pickle
    made a LONG_BINPUT of a huge index, and the unpickler spent 92 s and 8 GB sizing its memo table
    before failing."""
    original = (samples / "data.pkl").read_bytes()
    path = tmp_path / "data.pkl"
    path.write_bytes(_mutate(original, ("splice", (1 / 3, b"r!9\x15\xca\x9c"))))
    with pytest.raises(InputFileError, match=r"memo index \d+ at byte \d+ exceeds the pickle's \d+ bytes"):
        read_emdb_pickle(path)
