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


def test_subject_keypoints_chosen_consistently(sim):
    from emdb_core.ingest.keypoints import select_subject
    from emdb_core.io.emdb_pickle import read_emdb_pickle
    from emdb_core.io.images import read_mask
    from emdb_core.io.openpose import read_openpose_folder

    seq = next(sim.out.glob("P0/01_*"))
    frames = read_openpose_folder(seq / "keypoints", 150)
    for i in range(0, 150, 5):  # a bystander beside the subject in every 5th frame, listed first in half
        if len(frames[i]) == 1:
            other = frames[i][0].copy()
            other[:, :2] = (other[:, :2] - other[8, :2]) * 0.7 + other[8, :2] + [40.0, 5.0]
            frames[i].insert(i % 2, other)
    several = sum(len(people) > 1 for people in frames)
    chosen = select_subject(frames, lambda i: read_mask(seq / "masks" / f"{i:05d}.png"))
    assert chosen.choices == several >= 30 and chosen.empty == 0
    gt = read_emdb_pickle(next((sim.gt_out / "P0" / seq.name).glob("*_data.pkl")))
    body25 = [1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14]
    smpl = [12, 17, 19, 21, 16, 18, 20, 2, 5, 8, 1, 4, 7]
    kp = chosen.keypoints[:, body25]
    err = np.linalg.norm(kp[..., :2] - gt["kp2d"][:, smpl], axis=-1)
    per_frame = np.array([np.median(e[c > 0]) for e, c in zip(err, kp[..., 2])])
    assert per_frame.max() < 10.0  # the subject every time, never the second person


def test_unzipped_r3d_folder_reads_like_the_archive(sim, tmp_path):
    import zipfile

    archive = next(sim.out.glob("P0/00_*/phone.r3d"))
    with zipfile.ZipFile(archive) as z:
        z.extractall(tmp_path / "unzipped")
    a, b = R3DReader(archive), R3DReader(tmp_path / "unzipped")
    assert a.n_frames == b.n_frames == 150
    assert np.array_equal(a.rgb(7), b.rgb(7)) and np.array_equal(a.depth(7), b.depth(7))
    assert np.allclose(a.meta.T_world_cam_gl, b.meta.T_world_cam_gl)
