"""The catalogue of bad inputs: each ends in the project's clear input error naming the file (or,
where recoverable, a mask), and nothing on disk changes."""

import dataclasses
import hashlib
import json
import shutil
import zipfile

import lzfse
import numpy as np
import pytest

from emdb_core.io.em_log import read_em_log, write_em_log
from emdb_core.io.errors import InputFileError
from emdb_core.io.images import read_image
from emdb_core.io.openpose import read_openpose_frame
from emdb_core.io.record3d import R3DReader
from emdb_core.sync.clap import ClapNotFoundError, em_clap
from emdb_core.sync.resample import resample_to_frames


@pytest.fixture()
def seq(sim, tmp_path):
    src = next(sim.out.glob("P0/01_*"))
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    return dst


def _digest(folder):
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def _rewrite_r3d(src, dst, drop=(), replace=None):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for name in zin.namelist():
            if name in drop:
                continue
            zout.writestr(name, (replace or {}).get(name, zin.read(name)))


def _rows(log, keep):
    """``log`` with only the rows ``keep`` (an index or mask)."""
    return dataclasses.replace(log, timestamp_s=log.timestamp_s[keep], sensor_id=log.sensor_id[keep], p=log.p[keep],
                               q_wxyz=log.q_wxyz[keep], quality=log.quality[keep])


EM_CASES = {  # case: (what is done to the log, what the error says)
    "empty": (None, "cannot parse"),
    "truncated": (None, "cannot parse"),
    "nan": (lambda log: log.p.__setitem__((10, 0), np.nan), "NaN or infinite"),
    "non_unit": (lambda log: log.q_wxyz.__setitem__(5, 1.5 * log.q_wxyz[5]), "not unit"),
    "not_increasing": (lambda log: log.timestamp_s.__setitem__(np.nonzero(log.sensor_id == 0)[0][1],
                                                              log.timestamp_s[0] - 1.0), "not strictly increasing"),
    "zero_rows": (lambda log: _rows(log, np.zeros(len(log.timestamp_s), bool)), "no samples"),
    "duplicate_sample": (lambda log: _rows(log, np.sort(np.r_[np.arange(len(log.timestamp_s)),
                                                               np.nonzero(log.sensor_id == 3)[0][7]])),
                         "sensor 3 has two samples at timestamp"),
    "duplicate_names": (lambda log: dataclasses.replace(log, sensor_names=[log.sensor_names[0]]
                                                        * len(log.sensor_names)), "distinct names"),
}


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
@pytest.mark.parametrize("case", sorted(EM_CASES))
def test_bad_em_logs(seq, case, suffix):
    path = seq / "em.parquet"
    bad = seq / f"bad_{case}{suffix}"
    change, message = EM_CASES[case]
    if case == "empty":
        bad.write_bytes(b"")
    elif case == "truncated":
        bad.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    else:
        log = read_em_log(path)
        write_em_log(bad, change(log) or log)
    before = _digest(seq)
    with pytest.raises(InputFileError, match=f"{bad.name}.*{message}"):
        read_em_log(bad)
    assert _digest(seq) == before


@pytest.mark.parametrize("case, K, message", [
    ("zero_focal", [[0.0, 0, 80], [0, 200.0, 60], [0, 0, 1]], "focal lengths must be positive"),
    ("negative_focal", [[200.0, 0, 80], [0, -200.0, 60], [0, 0, 1]], "focal lengths must be positive"),
    ("skew", [[200.0, 5.0, 80], [0, 200.0, 60], [0, 0, 1]], "not a pinhole"),
    ("last_row", [[200.0, 0, 80], [0, 200.0, 60], [0, 0, 2]], "not a pinhole"),
    ("principal_point", [[200.0, 0, 800], [0, 200.0, 60], [0, 0, 1]], "principal point"),
])
def test_record3d_intrinsics_that_divide_or_index_are_checked(seq, tmp_path, case, K, message):
    src = seq / "phone.r3d"
    meta = json.loads(zipfile.ZipFile(src).read("metadata"))
    meta["K"] = np.asarray(K).T.ravel().tolist()  # column-major, as Record3D writes it
    bad = tmp_path / f"{case}.r3d"
    _rewrite_r3d(src, bad, replace={"metadata": json.dumps(meta).encode()})
    with pytest.raises(InputFileError, match=rf"{case}.r3d \[metadata.K\]: {message}"):
        R3DReader(bad)


def test_sensor_missing_entirely_is_masked_or_named(seq):
    log = read_em_log(seq / "em.parquet")
    gone = log.sensor_names.index("left_lower_leg")
    keep = log.sensor_id != gone
    log.timestamp_s, log.sensor_id, log.p, log.q_wxyz = (
        log.timestamp_s[keep],
        log.sensor_id[keep],
        log.p[keep],
        log.q_wxyz[keep],
    )
    log.quality = log.quality[keep]
    synced = resample_to_frames(log, 0.0, np.arange(10) / 30 + log.timestamp_s[0] + 0.5)
    assert not synced.valid[:, gone].any() and synced.valid[:, 0].any()
    wrist = log.sensor_names.index("left_wrist")
    keep = log.sensor_id != wrist
    log.timestamp_s, log.sensor_id, log.p, log.q_wxyz = (
        log.timestamp_s[keep],
        log.sensor_id[keep],
        log.p[keep],
        log.q_wxyz[keep],
    )
    with pytest.raises(ClapNotFoundError, match="left_wrist"):
        em_clap(log)


def test_corrupt_jpg_wrong_depth_and_missing_metadata(seq, tmp_path):
    src = seq / "phone.r3d"
    with zipfile.ZipFile(src) as z:
        depth = z.read("rgbd/0.depth")
    _rewrite_r3d(src, tmp_path / "jpg.r3d", replace={"rgbd/0.jpg": b"\xff\xd8 not a jpeg"})
    with pytest.raises(InputFileError, match=r"jpg.r3d \[rgbd/0.jpg\]"):
        R3DReader(tmp_path / "jpg.r3d").rgb(0)
    small = lzfse.compress(np.zeros((10, 10), np.float32).tobytes())
    _rewrite_r3d(src, tmp_path / "depth.r3d", replace={"rgbd/1.depth": small})
    with pytest.raises(InputFileError, match=r"rgbd/1.depth.*expected"):
        R3DReader(tmp_path / "depth.r3d").depth(1)
    assert R3DReader(tmp_path / "depth.r3d").depth(0).size == np.frombuffer(lzfse.decompress(depth), np.float32).size
    _rewrite_r3d(src, tmp_path / "nometa.r3d", drop=("metadata",))
    with pytest.raises(InputFileError, match=r"nometa.r3d \[metadata\]: missing entry"):
        R3DReader(tmp_path / "nometa.r3d")
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8\xff garbage")
    with pytest.raises(InputFileError, match="broken.jpg: not a decodable image"):
        read_image(tmp_path / "broken.jpg")


def test_openpose_wrong_keypoint_count(tmp_path):
    path = tmp_path / "000000000007_keypoints.json"
    path.write_text('{"people": [{"pose_keypoints_2d": ' + str([1.0] * 54) + '}]}')
    with pytest.raises(InputFileError, match="expected 75 finite numbers"):
        read_openpose_frame(path)
