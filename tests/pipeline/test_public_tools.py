"""The release and the evaluation as the public EMDB tools see them (``docs/formats.md``, "What the public
tools assume"), written from their documented behaviour: folder names parsed as EMDB's
``visualize.py``, WHAM, GVHMR and TRAM parse them; float32 arrays against float32 predictions;
male/female-only SMPL folders; and the EMDB1/EMDB2 figures against an independent per-frame
computation with smplx's own joints (``benchmarks/independent_evaluation.py``)."""

from __future__ import annotations

import os
import pickle
import shutil

import numpy as np
import pytest
import torch
from helpers import KEYS, MOVING, table_rows
from scipy.spatial.transform import Rotation

from benchmarks.independent_evaluation import CAMERA, GLOBAL, Recompute, compare
from benchmarks.independent_evaluation import main as independent_evaluation
from emdb_assets.assets.evaluation import baseline_evaluation, global_evaluation
from emdb_core.body.model import BodyModel, procedural_model_path
from emdb_core.body.sequence import SmplSequence, world_to_camera
from emdb_core.evaluation.cli import main as emdb_evaluate
from emdb_core.evaluation.predictions import HYBRIK_FOLDER, prediction_path, write_prediction
from emdb_core.evaluation.results_table import read_results
from emdb_core.geometry.camera import rigid
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.release.compatibility import float_arrays, layout_problems


def _evaluate(tmp_path, roots, predictions, split, *extra):
    out = tmp_path / f"{split}.parquet"
    emdb_evaluate(["--release", str(roots.release), "--predictions", str(predictions), "--split", split,
                   "--out", str(out), *extra])
    return read_results(out)


def test_folder_names_parse_as_the_public_tools_parse_them(sim, pipeline):
    """visualize.py: int() of the part before the first '_'; WHAM/GVHMR: name[:2] and name[3:]
    give the pickle's name; TRAM: every entry under P*/ is a sequence folder. The raw capture and
    the partition keys follow the same rule."""
    roots, _, _ = pipeline
    subjects = sorted(p for p in roots.release.iterdir() if p.name.startswith("P"))
    assert [p.name for p in subjects] == ["P0"]
    for subject in subjects:
        entries = sorted(os.listdir(subject))
        assert entries == sorted(p.parent.name for p in (sim.out / subject.name).glob("*/phone.r3d"))  # raw: one rule
        for name in entries:  # TRAM
            assert (subject / name).is_dir()
            assert int(name.split("_")[0]) in (0, 1)  # EMDB visualize.py
            index, rest = name[:2], name[3:]  # WHAM, GVHMR
            data = read_emdb_pickle(subject / name / f"{subject.name}_{index}_{rest}_data.pkl")
            assert data["name"] == f"{subject.name}_{name}" and data["name"] in KEYS
            assert (subject / name / f"{data['name']}_video.mp4").is_file()
    assert layout_problems(roots.release) == []


def test_layout_check_names_each_departure(pipeline, tmp_path):
    roots, _, _ = pipeline
    root = tmp_path / "release"
    shutil.copytree(roots.release / "P0" / MOVING, root / "P0" / MOVING)
    pkl = root / "P0" / MOVING / f"P0_{MOVING}_data.pkl"
    data = read_emdb_pickle(pkl)
    data["smpl"]["trans"] = data["smpl"]["trans"].astype(np.float64)
    pkl.write_bytes(pickle.dumps(data))
    (root / "P0" / "notes.txt").write_text("x")
    shutil.copytree(root / "P0" / MOVING, root / "P0" / "jog_circle")
    problems = layout_problems(root)
    assert len(problems) == 3, problems
    assert "not float32: smpl.trans" in problems[0]
    assert "jog_circle: not a sequence folder" in problems[1] and "notes.txt: not a sequence folder" in problems[2]


def test_release_arrays_are_float32_and_meet_float32_predictions(pipeline):
    """WHAM's EMDB-2 RTE: torch.from_numpy(trans[mask]) aligned against float32 predictions by a
    matrix product, which refuses float64; GVHMR casts with .float() and builds male/female only."""
    roots, _, _ = pipeline
    for pkl in sorted(roots.release.glob("*/*/*_data.pkl")):
        with open(pkl, "rb") as fh:
            data = pickle.load(fh)
        assert {k: a.dtype for k, a in float_arrays(data).items()} == {
            k: np.dtype(np.float32) for k in float_arrays(data)
        }
        assert data["gender"] in ("male", "female")
        mask = data["good_frames_mask"]
        gt = torch.from_numpy(data["smpl"]["trans"][mask])
        pred = gt + 0.01 * torch.ones_like(gt)
        cov = (gt - gt.mean(0)).T @ (pred - pred.mean(0))
        assert cov.dtype == torch.float32 and torch.isfinite(torch.linalg.svd(cov).S).all()
        with pytest.raises(RuntimeError):  # what a float64 release does to WHAM's script
            torch.from_numpy(data["smpl"]["trans"][mask].astype(np.float64)).T @ pred


def _known_predictions(roots, data, model_for):
    """A camera-frame prediction (root turned, body poses and shape perturbed) and a world-frame
    one (noisy body poses, in a world turned 30° and moved), written for external methods."""
    s = data["smpl"]
    rng = np.random.default_rng(3)
    world = SmplSequence(s["poses_root"], s["poses_body"], s["trans"], s["betas"], data["gender"])
    cam = world_to_camera(world, data["camera"]["extrinsics"].astype(np.float64), model_for)
    cam.poses_root = (Rotation.from_rotvec([0.0, 0.12, 0.05]) * Rotation.from_rotvec(cam.poses_root)).as_rotvec()
    cam.poses_body = cam.poses_body + rng.normal(0.0, 0.08, cam.poses_body.shape)
    cam.betas = cam.betas + np.r_[0.8, -0.5, np.zeros(8)]
    write_prediction(prediction_path(roots.predictions, "noisy", "P0", MOVING), cam)
    turned = world_to_camera(world, np.repeat(rigid(Rotation.from_rotvec([0.0, np.radians(30.0), 0.0]).as_matrix(),
                                                    np.array([2.0, 0.0, -1.0]))[None], data["n_frames"], 0), model_for)
    turned.frame, turned.poses_body = "world", s["poses_body"] + rng.normal(0.0, 0.05, s["poses_body"].shape)
    write_prediction(prediction_path(roots.predictions, "turned", "P0", MOVING), turned)


def test_stored_figures_equal_an_independent_smplx_computation(sim, pipeline, tmp_path):
    """baseline_evaluation (EMDB1) and global_evaluation (EMDB2), which run emdb-evaluate's code,
    against benchmarks/independent_evaluation.py's per-frame recomputation with smplx's own layer:
    our world fits moved into the phone's cameras and two known external predictions; then the
    script itself writes its table."""
    roots, run, _ = pipeline
    models: dict = {}
    data = read_emdb_pickle(roots.release / "P0" / MOVING / f"P0_{MOVING}_data.pkl")
    _known_predictions(roots, data, lambda g: models.setdefault(g, BodyModel(g)))
    run([baseline_evaluation, global_evaluation])
    recompute = Recompute(roots.outputs, sim.out, roots.release, roots.predictions)
    rows = compare(roots.reports / "baseline_evaluation.parquet", recompute)
    rows += compare(roots.reports / "global_evaluation.parquet", recompute)
    checked = {(p, m, k): (d, mean) for p, m, k, d, mean, _ in rows}
    for (protocol, method, metric), (diff, _) in checked.items():
        assert diff < (1e-4 if metric.endswith("_deg") else 1e-3), (protocol, method, metric, diff)
    assert {("emdb1", "stage2_fit", k) for k in (*CAMERA, "jitter_trans", "jitter_no_trans")} <= set(checked)
    assert {("emdb2", "stage2_fit", k) for k in GLOBAL} <= set(checked)
    assert 20 < checked["emdb1", "noisy", "mpjpe_mm"][1] < 200 and 3 < checked["emdb1", "noisy", "mpjae_deg"][1] < 20
    assert checked["emdb2", "turned", "wa_mpjpe100_mm"][1] > 10  # real errors, measured both ways
    independent_evaluation(["--outputs", str(roots.outputs), "--raw", str(sim.out), "--predictions",
                            str(roots.predictions), "--out", str(tmp_path / "independent.md")])
    assert len(table_rows(tmp_path / "independent.md")) == len(rows)


def test_a_perfect_prediction_scores_zero(pipeline, tmp_path):
    roots, _, _ = pipeline
    data = read_emdb_pickle(roots.release / "P0" / MOVING / f"P0_{MOVING}_data.pkl")
    s = data["smpl"]
    preds = tmp_path / "predictions"
    write_prediction(prediction_path(preds, "perfect", "P0", MOVING),
                     SmplSequence(s["poses_root"], s["poses_body"], s["trans"], s["betas"], data["gender"], "world"))
    world = _evaluate(tmp_path, roots, preds, "emdb2")["emdb2", "perfect"][0]
    sliding = world.per_frame.pop("foot_sliding_mm")  # the prediction's own motion on contact frames: the truth's
    assert 0 < sliding.mean() < 10
    for k, v in world.per_frame.items():
        assert np.abs(v).max() < 1e-6, k
    models: dict = {}
    cam = world_to_camera(SmplSequence(s["poses_root"], s["poses_body"], s["trans"], s["betas"], data["gender"]),
                          data["camera"]["extrinsics"].astype(np.float64), lambda g: models.setdefault(g, BodyModel(g)))
    write_prediction(prediction_path(preds, "perfect", "P0", MOVING), cam)
    camera = _evaluate(tmp_path, roots, preds, "emdb1")["emdb1", "perfect"][0]
    for k, v in camera.per_frame.items():
        tol = {"mm": 1e-3, "deg": 5e-4, "s2": 5e-3}[k.rsplit("_", 1)[1]]  # 0.0 at the printed digits:
        assert np.abs(v).max() < tol, k  # the float32 body model poses world and camera frames apart
    for k in ("jitter_trans", "jitter_no_trans"):
        assert camera.per_sequence[k] == pytest.approx(camera.per_sequence[f"{k}_gt"], abs=1e-3), k


def test_male_and_female_only_smpl_folders(pipeline, tmp_path, capsys):
    """An SMPL folder with male and female files only (GVHMR's setup): the release's gendered
    references and a gendered prediction evaluate; a neutral (HybrIK) prediction is refused with
    a one-line error naming the missing file."""
    roots, _, _ = pipeline
    smpl = tmp_path / "smpl"
    smpl.mkdir()
    for gender in ("male", "female"):
        shutil.copy(procedural_model_path(gender), smpl / f"SMPL_{gender.upper()}.pkl")
    data = read_emdb_pickle(roots.release / "P0" / MOVING / f"P0_{MOVING}_data.pkl")
    s = data["smpl"]
    preds = tmp_path / "predictions"
    write_prediction(prediction_path(preds, "truth", "P0", MOVING),
                     SmplSequence(s["poses_root"], s["poses_body"], s["trans"], s["betas"], data["gender"], "world"))
    a = _evaluate(tmp_path, roots, preds, "emdb2", "--smpl-dir", str(smpl))["emdb2", "truth"][0].per_frame
    b = _evaluate(tmp_path, roots, preds, "emdb2")["emdb2", "truth"][0].per_frame
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)  # the same files, the same numbers
    with pytest.raises(SystemExit) as exit_:  # world-frame predictions only: nothing to score on EMDB1
        _evaluate(tmp_path, roots, preds, "emdb1")
    assert exit_.value.code == 2 and "no camera-frame prediction of any emdb1 sequence" in capsys.readouterr().err
    folder = preds / "P0" / MOVING / HYBRIK_FOLDER
    folder.mkdir(parents=True)
    for i in range(data["n_frames"]):
        with open(folder / f"{i:06d}.pkl", "wb") as fh:
            pickle.dump({"pred_theta_mats": np.tile(np.eye(3), (24, 1, 1)), "pred_shape": np.zeros((1, 10)),
                         "transl": np.zeros((1, 3))}, fh)
    with pytest.raises(SystemExit) as exit_:
        _evaluate(tmp_path, roots, preds, "emdb1", "--smpl-dir", str(smpl), "--method", "HybrIK")
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("emdb-evaluate: error:") and "neutral" in err and "SMPL_NEUTRAL.pkl" in err


def test_a_bad_prediction_stops_the_evaluation_with_one_line(pipeline, tmp_path, capsys):
    """A prediction whose shape lies 40 SD from the mean: exit code 2 and one line naming the file
    and the field, no traceback."""
    roots, _, _ = pipeline
    data = read_emdb_pickle(roots.release / "P0" / MOVING / f"P0_{MOVING}_data.pkl")
    s = data["smpl"]
    preds = tmp_path / "predictions"
    path = prediction_path(preds, "wild", "P0", MOVING)
    write_prediction(path, SmplSequence(s["poses_root"], s["poses_body"], s["trans"], np.full(10, 40.0), "male",
                                        "world"))
    with pytest.raises(SystemExit) as exit_:
        _evaluate(tmp_path, roots, preds, "emdb2")
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and len(err) == 1, err
    assert err[0].startswith(f"emdb-evaluate: error: {path} [betas]: |β| up to 40 SD"), err
