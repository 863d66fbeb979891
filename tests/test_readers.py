import numpy as np
import pytest

from emdb_core.io.em_log import EMLog, read_em_log, write_em_log
from emdb_core.io.errors import InputFileError
from emdb_core.io.openpose import read_openpose_frame
from emdb_core.io.record3d import R3DReader


def _log(n=50):
    rng = np.random.default_rng(0)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return EMLog(np.repeat(np.arange(n // 2) / 60.0, 2), np.tile([0, 1], n // 2).astype(np.int16),
                 rng.normal(0, 0.3, (n, 3)), q, ["left_wrist", "right_wrist"], rng.random(n).astype(np.float32))


@pytest.mark.parametrize("ext", ["parquet", "csv"])
def test_em_log_round_trip(tmp_path, ext):
    log = _log()
    write_em_log(tmp_path / f"em.{ext}", log)
    back = read_em_log(tmp_path / f"em.{ext}")
    assert back.sensor_names == log.sensor_names
    assert np.allclose(back.p, log.p) and np.allclose(back.q_wxyz, log.q_wxyz)
    assert np.array_equal(back.sensor_id, log.sensor_id)


def test_em_log_bad_values_are_named(tmp_path):
    log = _log()
    log.p[3, 1] = np.nan
    write_em_log(tmp_path / "nan.csv", log)
    with pytest.raises(InputFileError, match=r"nan.csv \[py\]: NaN"):
        read_em_log(tmp_path / "nan.csv")
    log = _log()
    log.q_wxyz[0] *= 2
    write_em_log(tmp_path / "q.parquet", log)
    with pytest.raises(InputFileError, match="not unit"):
        read_em_log(tmp_path / "q.parquet")
    (tmp_path / "trunc.parquet").write_bytes((tmp_path / "q.parquet").read_bytes()[:100])
    with pytest.raises(InputFileError, match="trunc.parquet: cannot parse"):
        read_em_log(tmp_path / "trunc.parquet")


def test_truncated_r3d_and_bad_openpose(tmp_path, sim):
    src = next(sim.out.glob("P0/*/phone.r3d")).read_bytes()
    (tmp_path / "cut.r3d").write_bytes(src[: len(src) // 2])
    with pytest.raises(InputFileError, match="cut.r3d"):
        R3DReader(tmp_path / "cut.r3d")
    (tmp_path / "000000000000_keypoints.json").write_text('{"people": [{"pose_keypoints_2d": [1, 2]}]}')
    with pytest.raises(InputFileError, match=r"people\[0\].pose_keypoints_2d"):
        read_openpose_frame(tmp_path / "000000000000_keypoints.json")
