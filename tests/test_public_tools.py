"""The release and the evaluation as the public EMDB tools see them (``formats.md``, "How the public
tools read a release"), written from their documented behaviour: folder names parsed as EMDB's
``visualize.py``, WHAM, GVHMR and TRAM parse them; float32 arrays against float32 predictions;
male/female-only SMPL folders; and ``emdb-evaluate``'s figures against an independent per-frame
computation with smplx's own joints."""

from __future__ import annotations

import os
import pickle
import shutil

import numpy as np
import pytest
import smplx
import torch
from conftest import KEYS, MOVING
from scipy.spatial.transform import Rotation

from emdb_core.body.model import BodyModel, procedural_model_path
from emdb_core.evaluation.cli import main as emdb_evaluate
from emdb_core.evaluation.predictions import HYBRIK_FOLDER, prediction_path, write_prediction
from emdb_core.evaluation.results_table import read_results
from emdb_core.evaluation.smpl_sequence import SmplSequence, world_to_camera
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.release.compatibility import float_arrays, layout_problems

def _smplx_model(gender: str) -> smplx.SMPL:
    """smplx's own SMPL layer on the model file (no project code in the forward pass)."""
    return smplx.SMPL(model_path=str(procedural_model_path(gender)), gender=gender)


def _posed(model: smplx.SMPL, root, body, trans, betas):
    """smplx joints (T, 24, 3), vertices (T, V, 3) and global rotations (T, 24, 3, 3), float64 out."""
    f = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
    T = len(root)
    with torch.no_grad():
        out = model(global_orient=f(root), body_pose=f(body), transl=f(trans), betas=f(betas).reshape(-1, 10).expand(T, -1))
    local = Rotation.from_rotvec(np.concatenate([root, body], 1).reshape(-1, 3)).as_matrix().reshape(T, 24, 3, 3)
    glob, parents = np.zeros_like(local), model.parents.numpy()
    for j in range(24):
        glob[:, j] = local[:, j] if parents[j] < 0 else glob[:, parents[j]] @ local[:, j]
    return out.joints[:, :24].double().numpy(), out.vertices.double().numpy(), glob


def _similarity(x: np.ndarray, y: np.ndarray, scale: bool = True):
    """Least-squares s, R, t with s R x + t ≈ y for point sets (N, 3) (Umeyama 1991)."""
    mx, my = x.mean(0), y.mean(0)
    U, S, Vt = np.linalg.svd((y - my).T @ (x - mx) / len(x))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / ((x - mx) ** 2).sum(1).mean() if scale else 1.0
    return s, R, my - s * R @ mx


def _to_camera(T_cam_world, x):
    return np.einsum("tij,tnj->tni", T_cam_world[:, :3, :3], x) + T_cam_world[:, None, :3, 3]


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
        assert {k: a.dtype for k, a in float_arrays(data).items()} == {k: np.dtype(np.float32) for k in float_arrays(data)}
        assert data["gender"] in ("male", "female")
        mask = data["good_frames_mask"]
        gt = torch.from_numpy(data["smpl"]["trans"][mask])
        pred = gt + 0.01 * torch.ones_like(gt)
        cov = (gt - gt.mean(0)).T @ (pred - pred.mean(0))
        assert cov.dtype == torch.float32 and torch.isfinite(torch.linalg.svd(cov).S).all()
        with pytest.raises(RuntimeError):  # what a float64 release does to WHAM's script
            torch.from_numpy(data["smpl"]["trans"][mask].astype(np.float64)).T @ pred


def _noisy_camera_prediction(roots, model_for):
    data = read_emdb_pickle(roots.release / "P0" / MOVING / f"P0_{MOVING}_data.pkl")
    s = data["smpl"]
    world = SmplSequence(s["poses_root"], s["poses_body"], s["trans"], s["betas"], data["gender"])
    cam = world_to_camera(world, data["camera"]["extrinsics"].astype(np.float64), model_for)
    rng = np.random.default_rng(3)
    cam.poses_root = (Rotation.from_rotvec([0.0, 0.12, 0.05]) * Rotation.from_rotvec(cam.poses_root)).as_rotvec()
    cam.poses_body = cam.poses_body + rng.normal(0.0, 0.08, cam.poses_body.shape)
    cam.betas = cam.betas + np.r_[0.8, -0.5, np.zeros(8)]
    return data, cam


def test_camera_protocol_equals_an_independent_smplx_computation(pipeline, tmp_path):
    """A known camera-frame prediction through emdb-evaluate (EMDB1) against per-frame MPJPE,
    MPJPE-PA, MVE, MVE-PA, MPJAE and MPJAE-PA computed here from smplx's joints."""
    roots, _, _ = pipeline
    models: dict = {}
    data, cam = _noisy_camera_prediction(roots, lambda g: models.setdefault(g, BodyModel(g)))
    preds = tmp_path / "predictions"
    write_prediction(prediction_path(preds, "noisy", "P0", MOVING), cam)
    got = _evaluate(tmp_path, roots, preds, "emdb1")["emdb1", "noisy"][0].per_frame

    model = _smplx_model(data["gender"])
    good = data["good_frames_mask"]
    s = data["smpl"]
    gj, gv, gr = _posed(model, s["poses_root"], s["poses_body"], s["trans"], s["betas"])
    T = data["camera"]["extrinsics"].astype(np.float64)
    gj, gv, gr = _to_camera(T, gj)[good], _to_camera(T, gv)[good], (T[:, None, :3, :3] @ gr)[good]
    pj, pv, pr = _posed(model, cam.poses_root[good], cam.poses_body[good], 0 * cam.trans[good], cam.betas)
    want = {k: [] for k in ("mpjpe_mm", "mpjpe_pa_mm", "mve_mm", "mve_pa_mm", "mpjae_deg", "mpjae_pa_deg")}
    joints = [0, 1, 2, 4, 5, 16, 17, 18, 19]
    for f in range(int(good.sum())):
        pc, gc = (pj[f, 1] + pj[f, 2]) / 2, (gj[f, 1] + gj[f, 2]) / 2
        want["mpjpe_mm"].append(1000 * np.linalg.norm((pj[f] - pc) - (gj[f] - gc), axis=1).mean())
        want["mve_mm"].append(1000 * np.linalg.norm((pv[f] - pc) - (gv[f] - gc), axis=1).mean())
        sc, R, t = _similarity(pj[f], gj[f])
        want["mpjpe_pa_mm"].append(1000 * np.linalg.norm(sc * pj[f] @ R.T + t - gj[f], axis=1).mean())
        want["mve_pa_mm"].append(1000 * np.linalg.norm(sc * pv[f] @ R.T + t - gv[f], axis=1).mean())
        angle = lambda A: np.degrees(Rotation.from_matrix(A @ np.swapaxes(gr[f, joints], 1, 2)).magnitude())  # noqa: E731
        want["mpjae_deg"].append(angle(pr[f, joints]).mean())
        want["mpjae_pa_deg"].append(angle(R @ pr[f, joints]).mean())
    for k, v in want.items():
        tol = 1e-3 if k.endswith("_mm") else 1e-4
        np.testing.assert_allclose(got[k], v, atol=tol, rtol=0, err_msg=k)
    assert 20 < np.mean(want["mpjpe_mm"]) < 200 and 3 < np.mean(want["mpjae_deg"]) < 20  # a real error, measured


def test_global_protocol_equals_an_independent_smplx_computation(sim, pipeline, tmp_path):
    """A world-frame prediction (the truth with noisy body poses, in a world turned 30° and moved)
    through emdb-evaluate (EMDB2): W-MPJPE100 and WA-MPJPE100 per frame, recomputed here."""
    roots, _, _ = pipeline
    data = read_emdb_pickle(roots.release / "P0" / MOVING / f"P0_{MOVING}_data.pkl")
    s = data["smpl"]
    model = _smplx_model(data["gender"])
    good = data["good_frames_mask"]
    rng = np.random.default_rng(5)
    turn = Rotation.from_rotvec([0.0, np.radians(30.0), 0.0])
    body = s["poses_body"] + rng.normal(0.0, 0.05, s["poses_body"].shape)
    # turning the world about the origin turns the root and moves the translation about J_0 (pelvis)
    j0 = _posed(model, np.zeros((1, 3)), np.zeros((1, 69)), np.zeros((1, 3)), s["betas"])[0][0, 0]
    root = (turn * Rotation.from_rotvec(s["poses_root"])).as_rotvec()
    trans = turn.apply(s["trans"] + j0) - j0 + np.array([2.0, 0.0, -1.0])
    preds = tmp_path / "predictions"
    write_prediction(prediction_path(preds, "turned", "P0", MOVING),
                     SmplSequence(root, body, trans, s["betas"], data["gender"], "world"))
    got = _evaluate(tmp_path, roots, preds, "emdb2")["emdb2", "turned"][0].per_frame

    gj = _posed(model, s["poses_root"], s["poses_body"], s["trans"], s["betas"])[0][good]
    pj = _posed(model, root, body, trans, s["betas"])[0][good]
    want = {"w_mpjpe100_mm": [], "wa_mpjpe100_mm": []}
    for start in range(0, len(gj), 100):
        p, g = pj[start:start + 100], gj[start:start + 100]
        for key, n in (("w_mpjpe100_mm", 2), ("wa_mpjpe100_mm", len(p))):
            sc, R, t = _similarity(p[:n].reshape(-1, 3), g[:n].reshape(-1, 3))
            want[key] += list(1000 * np.linalg.norm(sc * p @ R.T + t - g, axis=-1).mean(-1))
    for k, v in want.items():
        np.testing.assert_allclose(got[k], v, atol=1e-3, rtol=0, err_msg=k)
    assert np.mean(want["wa_mpjpe100_mm"]) > 10  # the noisy body poses show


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
    camera = _evaluate(tmp_path, roots, preds, "emdb1", "--keep-trans")["emdb1", "perfect"][0]
    for k, v in camera.per_frame.items():
        tol = {"mm": 1e-3, "deg": 5e-4, "s2": 5e-3}[k.rsplit("_", 1)[1]]  # 0.0 at the printed digits:
        assert np.abs(v).max() < tol, k  # the float32 body model poses world and camera frames apart
    assert camera.per_sequence["jitter"] == pytest.approx(camera.per_sequence["jitter_gt"], abs=1e-3)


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
