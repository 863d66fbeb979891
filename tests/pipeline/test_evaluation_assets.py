"""Evaluation and release assets on the simulated capture: the accuracy report against an
independent recomputation, the release read back with the public EMDB code's loading logic,
baseline/global evaluation of external predictions with known answers, splits, statistics and
the phone-pose accuracy."""

from __future__ import annotations

import json
import pickle

import cv2
import numpy as np
import pytest
from helpers import KEYS, MOVING, STUDIO, picture, table_column

import emdb_core
from emdb_assets.assets.evaluation import baseline_evaluation, global_evaluation, phone_pose_accuracy
from emdb_assets.gallery import PICTURES
from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import SmplSequence, world_to_camera
from emdb_core.evaluation import metrics as M
from emdb_core.evaluation.phone_alignment import align_phone_to_tag
from emdb_core.evaluation.predictions import HYBRIK_FOLDER, prediction_path, write_prediction
from emdb_core.evaluation.results_table import read_results
from emdb_core.geometry.rotations import aa_to_matrix, matrix_to_aa
from emdb_core.ingest.fingerprint import file_sha256
from emdb_core.io.arkit_poses import read_arkit_poses
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.io.record3d import R3DReader
from emdb_core.render.plots import line_plot_png
from emdb_core.synthetic.apriltag_recordings import sigma_offset


def _gt(sim, seq):
    return read_emdb_pickle(sim.gt_out / "P0" / seq / f"P0_{seq}_data.pkl")


def test_accuracy_report_matches_an_independent_recomputation(sim, fitted, pipeline):
    roots, _, events = pipeline
    out, _ = fitted
    model = BodyModel("male")
    pools = {name: {"pa": [], "ae": []} for name in ("stage1_fit", "stage2_fit")}
    gt = _gt(sim, STUDIO)  # the only studio sequence
    g = numpy_forward(
        model, gt["smpl"]["poses_root"], gt["smpl"]["poses_body"], gt["smpl"]["trans"], gt["smpl"]["betas"]
    )
    for name in pools:
        fit = SmplSequence.load(out / "P0" / STUDIO / f"{name}.npz")
        p = numpy_forward(model, fit.poses_root, fit.poses_body, fit.trans, fit.betas)
        pools[name]["pa"] = M.mpjpe_pa_mm(p["joints"], g["joints"])
        pools[name]["ae"] = M.mpjae_pa_deg(p["rot_global"], g["rot_global"], p["joints"], g["joints"])
    results = read_results(out / "P0" / STUDIO / "sequence_evaluation.parquet")
    for name, pool in pools.items():
        r = results["accuracy", name][0]
        np.testing.assert_allclose(r.per_frame["mpjpe_pa_mm"], pool["pa"], atol=1e-6)
        np.testing.assert_allclose(r.per_frame["mpjae_pa_deg"], pool["ae"], atol=1e-6)
    # the image alignment: the fit through the phone's estimated cameras, the truth through the true ones
    fit = SmplSequence.load(out / "P0" / STUDIO / "stage2_fit.npz")
    p = numpy_forward(model, fit.poses_root, fit.poses_body, fit.trans, fit.betas)["joints"]
    r3d = R3DReader(sim.out / "P0" / STUDIO / "phone.r3d")
    K, T_est, T_true = r3d.meta.K, r3d.T_cam_world(), gt["camera"]["extrinsics"].astype(np.float64)

    def pixels(T, x):
        c = np.einsum("tij,tnj->tni", T[:, :3, :3], x) + T[:, None, :3, 3]
        return c[..., :2] / c[..., 2:] * np.diag(K)[:2] + K[:2, 2]

    align = np.linalg.norm(pixels(T_est, p) - pixels(T_true, g["joints"]), axis=-1).mean(axis=1)
    image = results["image", "stage2_fit"][0]
    np.testing.assert_allclose(image.per_frame["align_px"], align[gt["good_frames_mask"]], rtol=1e-5)
    assert 0 < np.mean(align) < 0.1 * r3d.meta.width
    assert 50 < np.nanmean(image.per_frame["iou_pct"]) <= 100
    report = (roots.reports / "accuracy_report.md").read_text()
    s2 = next(line for line in report.splitlines() if line.startswith("| Stage 2 |"))
    assert f"{pools['stage2_fit']['pa'].mean():.1f} ± {pools['stage2_fit']['pa'].std():.1f}" in s2
    assert "23.7 ± 7.5" in s2 and "1 studio sequences, 150 frames" in report
    assert events["accuracy_report", None]["report"].value == report
    meta = events["sequence_evaluation", KEYS[1]]
    assert picture(meta, "root_trajectory_top_down").std() > 0
    summary = events["sequence_evaluation", KEYS[0]]["summary"]  # the studio sequence's, typed
    assert table_column(summary, "fit")[-1] == "ground truth" and {c.name: c.type for c in summary.schema.columns}[
        "MPJPE-PA [mm]"] == "float"
    s2 = table_column(summary, "MPJPE-PA [mm]")[table_column(summary, "fit").index("stage2_fit")]
    assert s2 == pytest.approx(pools["stage2_fit"]["pa"].mean(), rel=1e-6)


def test_splits_and_statistics(pipeline):
    roots, _, events = pipeline
    assert events["emdb1_split", None]["members"].value == KEYS[1]  # the only in-the-wild sequence
    assert events["emdb2_split", None]["members"].value == KEYS[1]
    stats = json.loads((roots.reports / "dataset_statistics.json").read_text())
    assert (stats["subjects"], stats["sequences"], stats["frames"]) == (1, 2, 300)
    assert stats["minutes"] == pytest.approx(10 / 60)
    assert stats["per_location"]["MVS"]["percent_frames"] == pytest.approx(50.0)
    assert stats["per_gender"] == {"male": {"frames": 300, "sequences": 2, "percent_frames": 100.0}}


def test_release_loads_with_the_public_reader_logic(sim, pipeline):
    """What the public EMDB code does: glob */*/*_data.pkl, plain pickle.load, emdb1 flag, SMPL with
    betas repeated, world->camera with the extrinsics; the kp2d are the reprojected joints."""
    roots, _, events = pipeline
    files = sorted(roots.release.glob("*/*/*_data.pkl"))
    assert [f.parent.name for f in files] == [STUDIO, MOVING]
    model = BodyModel("male")
    for f in files:
        with open(f, "rb") as fh:
            data = pickle.load(fh)
        n = data["n_frames"]
        assert data["name"] == f"P0_{f.parent.name}" and data["emdb1"] == (f.parent.name == MOVING)
        assert data["smpl"]["poses_body"].shape == (n, 69) and data["smpl"]["betas"].shape == (10,)
        assert data["good_frames_mask"].dtype == bool and data["camera"]["extrinsics"].shape == (n, 4, 4)
        s = data["smpl"]
        out = numpy_forward(model, s["poses_root"], s["poses_body"], s["trans"], np.repeat(s["betas"][None], n, 0))
        w2c = data["camera"]["extrinsics"]
        j = np.matmul(w2c[:, None], np.concatenate([out["joints"], np.ones((n, 24, 1))], -1)[..., None])[..., :3, 0]
        uv = (
            j[..., :2] / j[..., 2:] @ np.diag(data["camera"]["intrinsics"][[0, 1], [0, 1]])
            + data["camera"]["intrinsics"][:2, 2]
        )
        good = data["good_frames_mask"]
        assert np.abs(uv[good] - data["kp2d"][good]).max() < 1e-3
        r3d = R3DReader(sim.out / "P0" / f.parent.name / "phone.r3d")
        images = sorted((f.parent / "images").glob("*.jpg"))
        assert len(images) == n and images[7].read_bytes() == r3d.rgb_jpeg(7)
        video = cv2.VideoCapture(str(f.parent / f"P0_{f.parent.name}_video.mp4"))
        assert (
            int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == n
            and int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 2 * r3d.meta.width
        )
    assert events["emdb_release", None]["emdb1_sequences"].value == 1


def test_release_says_what_made_each_sequence(pipeline):
    """release.json: every sequence made from EMP's fit, with its refinement, the body model's
    file and hash and the code version; nothing but sequence folders under P0/."""
    roots, _, _ = pipeline
    made = json.loads((roots.release / "release.json").read_text())["sequences"]
    model = BodyModel("male")
    assert [m["name"] for m in made] == KEYS
    for m in made:
        assert (m["fit"], m["refinement"], m["stage3_preset"]) == ("emp_fit", "temporal_fit", "not used")
        assert m["body_model"] == {"source": "procedural", "gender": "male", "file": model.path.name,
                                   "sha256": file_sha256(model.path)}
        assert m["code_version"].startswith(emdb_core.__version__)
    assert sorted(p.name for p in (roots.release / "P0").iterdir()) == sorted([STUDIO, MOVING])


def _camera_prediction(roots, seq, model_for, root_offset_deg=0.0):
    """The release reference of ``seq`` in camera coordinates, its root turned by a known angle."""
    data = read_emdb_pickle(roots.release / "P0" / seq / f"P0_{seq}_data.pkl")
    s = data["smpl"]
    world = SmplSequence(s["poses_root"], s["poses_body"], s["trans"], s["betas"], data["gender"])
    cam = world_to_camera(world, data["camera"]["extrinsics"], model_for)
    if root_offset_deg:
        cam.poses_root = matrix_to_aa(
            aa_to_matrix(np.array([0.0, np.radians(root_offset_deg), 0.0])) @ aa_to_matrix(cam.poses_root)
        )
    return cam, world


def test_baseline_evaluation_of_external_predictions(pipeline):
    roots, run, events = pipeline
    models = {}
    def model_for(g):
        return models.setdefault(g, BodyModel(g))

    exact, _ = _camera_prediction(roots, MOVING, model_for)
    write_prediction(prediction_path(roots.predictions, "exact", "P0", MOVING), exact)
    turned, _ = _camera_prediction(roots, MOVING, model_for, root_offset_deg=7.0)
    write_prediction(prediction_path(roots.predictions, "turned", "P0", MOVING), turned)
    # HybrIK's layout: per-frame pickles of rotation matrices, shape and a translation (neutral model)
    folder = roots.predictions / "P0" / MOVING / HYBRIK_FOLDER
    folder.mkdir(parents=True)
    rots = aa_to_matrix(np.concatenate([exact.poses_root, exact.poses_body], 1).reshape(-1, 24, 3))
    for i in range(exact.n_frames):
        with open(folder / f"{i:06d}.pkl", "wb") as fh:
            pickle.dump({"pred_theta_mats": rots[i].reshape(1, 216), "pred_shape": exact.betas[None],
                         "transl": exact.trans[i][None]}, fh)
    run([baseline_evaluation])
    results = read_results(roots.reports / "baseline_evaluation.parquet")
    e = {m: {k: v.mean() for k, v in results["emdb1", m][0].per_frame.items()} for m in ("exact", "turned", "HybrIK")}
    assert max(e["exact"][k] for k in ("mpjpe_mm", "mpjpe_pa_mm", "mve_mm", "mve_pa_mm")) < 1e-2
    assert e["exact"]["mpjae_deg"] < 1e-4  # stable geodesic angle: no arccos floor (~0.02° in float32)
    assert e["turned"]["mpjae_deg"] == pytest.approx(7.0, abs=0.01)  # every global rotation turned by 7°
    assert e["turned"]["mpjae_pa_deg"] < 1e-3 and e["turned"]["mpjpe_pa_mm"] < 1e-2
    assert e["HybrIK"]["mpjae_deg"] < 1e-3  # same rotations; only the neutral body differs
    assert 0 < e["HybrIK"]["mpjpe_mm"] < 60
    report = events["baseline_evaluation", None]["report"].value
    assert "| exact |" in report and "| HybrIK |" in report and "103.0 ± 44.3" in report


def test_global_evaluation_against_ground_truth(sim, pipeline):
    roots, run, _ = pipeline
    gt = _gt(sim, MOVING)
    s = gt["smpl"]
    write_prediction(prediction_path(roots.predictions, "truth", "P0", MOVING),
                     SmplSequence(s["poses_root"], s["poses_body"], s["trans"], s["betas"], "male", "world"))
    run([global_evaluation], run_config={"ops": {"global_evaluation": {"config": {"reference": "ground_truth"}}}})
    results = read_results(roots.reports / "global_evaluation.parquet")
    truth = results["emdb2", "truth"][0].per_frame
    for k in ("g_mpjpe_mm", "g_mve_mm", "w_mpjpe100_mm", "wa_mpjpe100_mm", "rte_percent", "root_error_mm"):
        assert truth[k].max() < 1e-3, k
    s2 = results["emdb2", "stage2_fit"][0].per_frame
    assert 0 < s2["root_error_mm"].mean() < 100 and 0 < s2["w_mpjpe100_mm"].mean() < 200


def test_phone_pose_accuracy_on_the_simulated_recording(sim, pipeline):
    roots, run, events = pipeline
    run([phone_pose_accuracy], "P0")
    meta = events["phone_pose_accuracy", "P0"]
    truth = json.loads((sim.gt_out / "P0" / "phone_tag_truth.json").read_text())
    # the known answer: the same alignment on the true tag poses (ARKit's own error, no detection's).
    # Its transform is not compared: over this 3 s clip the slow ARKit error and the tag's unknown
    # offset trade centimetres of the transform for the same residuals.
    T_tag = np.array(truth["T_studio_phone_cv"]).reshape(-1, 4, 4) @ sigma_offset(
        np.array(truth["R_phone_to_tag"]), np.array(truth["t_phone_to_tag"]))
    best = align_phone_to_tag(read_arkit_poses(sim.out / "P0" / "phone_tag" / "arkit_poses.json"), T_tag)
    assert meta["position_error_mean_m"].value == pytest.approx(best.pos_err_m.mean(), abs=0.003)
    # the tag's orientation, detected in the small studio images, adds its own error to ARKit's
    assert best.rot_err_deg.mean() - 0.15 < meta["rotation_error_mean_deg"].value < 1.5


def test_metadata_pictures_for_the_gallery(pipeline, fitted, sim):
    """Every gallery picture is in its asset's metadata; the overlays draw the body over the frame."""
    _, _, events = pipeline
    key = f"P0_{STUDIO}"
    images = {}
    for name, asset, entry in PICTURES:
        meta = events.get((asset, key)) or fitted[1][STUDIO][asset]
        images[name] = picture(meta, entry)
        assert images[name].shape[0] > 100 and images[name].shape[1] > 150, name
    r3d = R3DReader(sim.out / "P0" / STUDIO / "phone.r3d")
    frame = r3d.rgb(r3d.n_frames // 2)[..., ::-1]
    for name in ("release_overlay.png", "emp_overlay.png"):
        changed = (np.abs(images[name].astype(int) - frame).max(axis=-1) > 30).mean()
        assert images[name].shape == frame.shape and 0.03 < changed < 0.6, (name, changed)


def test_a_plot_with_nothing_that_varies_is_a_picture_that_says_so():
    """Stage 3 run for one epoch has flat loss curves: the plot of its terms must not fail."""
    png = line_plot_png([], "E_S3 terms per epoch", "epoch", "weighted loss", log_y=True)
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.ndim == 3 and img.std() > 0
