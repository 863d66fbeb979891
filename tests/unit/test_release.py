"""Release modules on small synthetic inputs: record checks, splits, statistics, prediction files,
restricted unpickling and atomic folders."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from emdb_core.atomic import atomic_directory
from emdb_core.body.sequence import SmplSequence
from emdb_core.evaluation.against_reference import reference_sequence
from emdb_core.evaluation.predictions import (
    available_methods,
    load_method,
    prediction_path,
    read_hybrik,
    write_prediction,
)
from emdb_core.io.emdb_pickle import emdb_record, write_emdb_pickle
from emdb_core.io.errors import InputFileError
from emdb_core.io.release_reader import load_sequence, sequence_roots
from emdb_core.release.compatibility import float_arrays
from emdb_core.release.splits import SequenceFeatures, SplitConfig, choose_splits
from emdb_core.release.statistics import SequenceInfo, release_statistics, statistics_markdown

RNG = np.random.default_rng(3)


def _record(name: str, n: int = 8, emdb1: bool = False) -> dict:
    boxes = np.tile([10.0, 10.0, 50.0, 80.0], (n, 1))
    boxes[2] = 0.0  # an empty box is listed as invalid
    good = np.ones(n, bool)
    good[5] = False
    return emdb_record(
        name,
        "female",
        RNG.normal(size=(n, 3)),
        RNG.normal(size=(n, 69)),
        RNG.normal(size=(n, 3)),
        RNG.normal(size=10),
        np.eye(3),
        np.tile(np.eye(4), (n, 1, 1)),
        64,
        48,
        RNG.normal(size=(n, 24, 2)),
        good,
        boxes,
        emdb1=emdb1,
    )


def test_record_round_trip_and_split_filter(tmp_path):
    for seq, flag in (("a_walk", True), ("b_sit", False)):
        write_emdb_pickle(tmp_path / "P3" / seq / f"P3_{seq}_data.pkl", _record(f"P3_{seq}", emdb1=flag))
    # a folder still being written (staged under a hidden name) is not a sequence, as for glob.glob
    write_emdb_pickle(tmp_path / ".staging" / ".c_run.tmp" / "P3_c_run_data.pkl", _record("P3_c_run"))
    assert [p.name for p in sequence_roots(tmp_path)] == ["a_walk", "b_sit"]
    assert all(a.dtype == np.float32 for a in float_arrays(load_sequence(tmp_path / "P3" / "a_walk")).values())
    assert [p.name for p in sequence_roots(tmp_path, "emdb1")] == ["a_walk"]
    d = load_sequence(tmp_path / "P3" / "a_walk")
    assert list(d["bboxes"]["invalid_idxs"]) == [2, 5]
    seq, T = reference_sequence(d)
    assert seq.betas.shape == (8, 10) and T.shape == (8, 4, 4) and seq.gender == "female"
    with pytest.raises(ValueError, match="unknown split"):
        sequence_roots(tmp_path, "emdb3")


@pytest.mark.parametrize("corrupt, message", [
    (lambda d: d.pop("kp2d"), "missing keys"),
    (lambda d: d["smpl"].update(poses_body=np.zeros((8, 63))), r"smpl.poses_body must be an array \(8, 69\)"),
    (lambda d: d.update(good_frames_mask=np.ones(8)), "good_frames_mask must be bool"),
    (lambda d: d["smpl"]["trans"].__setitem__((0, 0), np.nan), "smpl.trans must be finite"),
    (lambda d: d.update(gender="robot"), "gender must be one of"),
])
def test_bad_records_name_the_file_and_the_problem(tmp_path, corrupt, message):
    d = _record("P0_x")
    corrupt(d)
    write_emdb_pickle(tmp_path / "P0" / "x" / "P0_x_data.pkl", d)
    with pytest.raises(InputFileError, match=f"P0_x_data.pkl.*{message}"):
        load_sequence(tmp_path / "P0" / "x")


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_hybrik_reader_refuses_code_and_checks_frames(tmp_path):
    folder = tmp_path / "hybrIK-out"
    folder.mkdir()
    for i in range(3):
        with open(folder / f"{i:04d}.pkl", "wb") as fh:
            pickle.dump({"pred_theta_mats": np.tile(np.eye(3), (24, 1, 1)), "pred_shape": np.zeros((1, 10)),
                         "transl": np.ones((1, 3))}, fh)
    seq = read_hybrik(folder, 3)
    assert seq.frame == "camera" and seq.gender == "neutral" and np.abs(seq.poses_body).max() < 1e-12
    with pytest.raises(InputFileError, match="3 frames, the sequence has 4"):
        read_hybrik(folder, 4)
    with open(folder / "0003.pkl", "wb") as fh:
        pickle.dump(_Evil(), fh)
    with pytest.raises(InputFileError, match="0003.pkl.*not allowed"):
        read_hybrik(folder)


def test_project_prediction_files(tmp_path):
    seq = SmplSequence(RNG.normal(size=(5, 3)), RNG.normal(size=(5, 69)), RNG.normal(size=(5, 3)), np.zeros(10),
                       "male", "camera")
    write_prediction(prediction_path(tmp_path, "mine", "P1", "s"), seq)
    assert available_methods(tmp_path) == ["mine"]
    back = load_method(tmp_path, "mine", "P1", "s", 5)
    assert np.array_equal(back.poses_body, seq.poses_body) and back.gender == "male"
    assert load_method(tmp_path, "mine", "P1", "other", 5) is None
    with pytest.raises(InputFileError, match="5 frames, the sequence has 6"):
        load_method(tmp_path, "mine", "P1", "s", 6)
    np.savez(prediction_path(tmp_path, "mine", "P1", "bad"), poses_root=np.zeros((5, 3)), frame=np.asarray("image"))
    with pytest.raises(InputFileError, match="bad.npz: missing arrays"):
        load_method(tmp_path, "mine", "P1", "bad", 5)


def _features(name, location, spread, occ, speed, path, cam=3.0):
    return SequenceFeatures(name, location, 300, spread, occ, speed, path, cam)


def test_splits_rank_difficulty_and_require_trajectories():
    feats = [_features("studio", "MVS", 9.0, 0.9, 9.0, 50.0),
             _features("easy", "outdoor", 0.1, 0.01, 0.2, 30.0),
             _features("hard", "outdoor", 0.5, 0.30, 1.5, 2.0),
             _features("medium", "indoor", 0.3, 0.10, 0.8, 12.0, cam=0.5)]
    rows = {r["name"]: r for r in choose_splits(feats, SplitConfig(emdb1_fraction=0.34))}
    assert [n for n, r in rows.items() if r["emdb1"]] == ["hard"]  # round(0.34 × 3) = 1, the studio never counts
    assert [n for n, r in rows.items() if r["emdb2"]] == ["easy"]  # "medium"'s camera barely moves
    assert rows["hard"]["difficulty"] > rows["medium"]["difficulty"] > rows["easy"]["difficulty"]
    assert np.isnan(rows["studio"]["difficulty"])


def test_statistics_shares_and_quartiles():
    infos = [SequenceInfo("P0", "a", "MVS", "jump", 300, 30.0, "male"),
             SequenceInfo("P0", "b", "outdoor", "walk", 900, 30.0, "male"),
             SequenceInfo("P5", "c", "indoor", "dance", 600, 30.0, "female")]
    s = release_statistics(infos)
    assert (s["subjects"], s["sequences"], s["frames"]) == (2, 3, 1800) and s["minutes"] == pytest.approx(1.0)
    assert s["per_gender"]["female"]["percent_frames"] == pytest.approx(100 / 3)
    assert s["length_s"]["median"] == pytest.approx(20.0) and s["length_s"]["max"] == pytest.approx(30.0)
    assert "| P5 | c | indoor | dance | 600 |" in statistics_markdown(infos, s)


def test_atomic_directory_replaces_whole_or_not_at_all(tmp_path):
    target = tmp_path / "seq"
    with atomic_directory(target) as tmp:
        (tmp / "a.txt").write_text("old")
    with pytest.raises(RuntimeError), atomic_directory(target) as tmp:
        (tmp / "a.txt").write_text("new, unfinished")
        raise RuntimeError("killed")
    assert (target / "a.txt").read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["seq"]
    with atomic_directory(target) as tmp:
        (tmp / "b.txt").write_text("new")
    assert [p.name for p in target.iterdir()] == ["b.txt"] and [p.name for p in tmp_path.iterdir()] == ["seq"]


def _hybrik_frame(path, R=None, **over):
    frame = {"pred_theta_mats": np.tile(np.eye(3), (24, 1, 1)) if R is None else R, "pred_shape": np.zeros((1, 10)),
             "transl": np.ones((1, 3)), **over}
    with open(path, "wb") as fh:
        pickle.dump(frame, fh)


@pytest.mark.parametrize("field, value, message", [
    ("pred_theta_mats", np.tile(np.diag([1.0, 1.0, -1.0]), (24, 1, 1)), "not rotation matrices"),  # a reflection
    ("pred_theta_mats", np.tile(2 * np.eye(3), (24, 1, 1)), "not rotation matrices"),
    ("pred_shape", np.full((1, 10), 40.0), r"\|β\| up to 40 SD"),
    ("transl", np.array([[np.nan, 0.0, 1.0]]), "NaN"),
    ("pred_shape", np.zeros((1, 9)), "shape"),
    ("transl", "far", "not a numeric array"),
])
def test_hybrik_frames_are_checked_field_by_field(tmp_path, field, value, message):
    """Each HybrIK field against what the format (its size, numbers) and physics (a rotation, a
    human shape) allow; the error names the file and the field."""
    folder = tmp_path / "hybrIK-out"
    folder.mkdir()
    _hybrik_frame(folder / "0000.pkl")
    _hybrik_frame(folder / "0001.pkl", **{field: value})
    with pytest.raises(InputFileError, match=rf"0001.pkl \[{field}\]: .*({message})"):
        read_hybrik(folder)


@pytest.mark.parametrize("field, value, message", [
    ("betas", np.full(10, 11.0), r"\[betas\]: \|β\| up to 11 SD"),
    ("trans", np.full((5, 3), 4000.0), r"\[trans\]: up to 6.93e\+03 m"),
    ("gender", np.asarray("robot"), r"\[gender\]: must be one of"),
    ("frame", np.asarray("image"), r"\[frame\]: must be one of"),
    ("poses_body", np.zeros((5, 72)), r"\[poses_body\]: shape \(5, 72\)"),
    ("poses_root", np.full((5, 3), np.inf), r"\[poses_root\]: contains NaN or inf"),
])
def test_project_predictions_are_checked_field_by_field(tmp_path, field, value, message):
    arrays = {"poses_root": np.zeros((5, 3)), "poses_body": np.zeros((5, 69)), "trans": np.zeros((5, 3)),
              "betas": np.zeros(10), "frame": np.asarray("camera"), field: value}
    path = prediction_path(tmp_path, "mine", "P1", "s")
    path.parent.mkdir(parents=True)
    np.savez(path, **arrays)
    with pytest.raises(InputFileError, match=rf"s.npz {message}"):
        load_method(tmp_path, "mine", "P1", "s", 5)
