"""Calibration against the simulator's truth (paper noise): rig source offset, body shape, skin
offsets. One dedicated capture with a full 15 s Apriltag recording (studio at 10 fps).

Bounds are the bench's measured figures (seed 11) with margin: the EM field distortion biases the
source offset (4.4 mm, 0.52°); the person's own surface and the detector's keypoint offsets leave
the shape registration at 15 mm mean T-pose vertex error (17 mm for the mean shape) and, through
the anchors, the skin-to-sensor offsets at a 23 mm / 2.7° median against the true ones."""

import json

import numpy as np
import pytest
import torch
from helpers import run_sim

from emdb_core.body.model import BodyModel
from emdb_core.calibration.body_calibration import calibrate_skin_offsets
from emdb_core.calibration.rig import calibrate_rig
from emdb_core.calibration.shape import (
    PAPER_REGISTRATION,
    e_s,
    register_shape,
    triangulate_keypoints,
    vertex_normals,
)
from emdb_core.geometry.rotations import geodesic_deg
from emdb_core.ingest import layout
from emdb_core.io.openpose import frame_name, read_openpose_frame
from emdb_core.io.studio import read_mesh, read_studio_cameras
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.synthetic.apriltag_recordings import studio_cameras
from emdb_core.synthetic.profiles import PROFILES
from emdb_core.synthetic.simulate import SOURCE_V_OFFSET_M
from emdb_core.synthetic.studio_subject import write_scan
from emdb_core.synthetic.subject import make_subject


def tpose_vertex_error(model: BodyModel, betas_a: np.ndarray, betas_b: np.ndarray) -> float:
    """Mean per-vertex distance [m] of two shapes in the T-pose, pelvis-aligned."""
    va, vb = model.rest_vertices(betas_a), model.rest_vertices(betas_b)
    J = model.J_regressor.cpu().numpy()
    va, vb = va - J[0] @ va, vb - J[0] @ vb
    return float(np.linalg.norm(va - vb, axis=1).mean())


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return run_sim(tmp_path_factory.mktemp("calib"), sequences=1, seconds=4.0, width=64, height=48,
                   apriltag_seconds=15.0, studio_fps=10.0, calibration_fps=30.0, studio_cameras=8, seed=11)


@pytest.fixture(scope="module")
def rig(capture):
    return calibrate_rig(capture.out / "rig" / "apriltag_recording")


@pytest.fixture(scope="module")
def shape(capture):
    truth = json.loads((capture.gt_out / "P0" / "truth.json").read_text())
    model = BodyModel(truth["gender"])
    studio = capture.out / "P0" / "studio"
    cams = read_studio_cameras(studio / "cameras.json")
    kp3d = triangulate_keypoints(cams, [read_openpose_frame(studio / "scan_keypoints" / c.name / frame_name(0))[0]
                                        for c in cams])
    scan = read_mesh(studio / "scan.ply")
    return model, truth, register_shape(model, np.asarray(scan.vertices), np.asarray(scan.vertex_normals), kp3d)


def test_source_offset_accuracy(capture, rig):
    offsets, track = rig
    truth = json.loads((capture.gt_out / "rig" / "truth.json").read_text())
    assert np.linalg.norm(offsets.t_source - truth["t_tag_to_source"]) <= 0.007
    assert geodesic_deg(offsets.R_source, np.asarray(truth["R_tag_to_source"])) <= 1.0
    assert np.median(np.linalg.norm(offsets.t_tags - np.asarray(truth["t_sensor_to_tag"]), axis=1)) <= 0.004
    assert track.seen().mean() > 0.9 and np.nanmedian(track.rms_px) < 1.0
    assert 0.003 < offsets.pos_median_m < 0.03  # the EM errors (about 1 cm) dominate the residual


def test_shape_registration(shape):
    model, truth, fit = shape
    err = tpose_vertex_error(model, fit.betas, np.asarray(truth["betas"]))
    assert err <= 0.02, err
    assert err < tpose_vertex_error(model, np.zeros(10), np.asarray(truth["betas"]))
    assert fit.keypoint_rms_m < 0.05 and fit.model_to_scan_m < 0.015


def test_skin_to_sensor_offsets(capture, rig, shape):
    model, truth, fit = shape
    skin = calibrate_skin_offsets(capture.out / "P0" / "calibration", capture.out / "P0" / "studio" / "cameras.json",
                                  BodySensors(model), fit.betas, rig[0])
    pos = np.linalg.norm(skin.v - np.asarray(truth["v_offset"]), axis=1)
    ang = geodesic_deg(skin.Q, np.asarray(truth["Q_offset"]))
    assert np.median(pos) <= 0.03 and np.median(ang) <= 4.0, (pos, ang)
    assert np.all(skin.n_frames >= 10)


def test_the_surface_terms_gradient_is_the_same_on_every_evaluation():
    """The registration is reproducible to the bit: the gradient of E_S through the normals and the
    nearest-vertex matches (indices repeated, as many scan points share a vertex) is the same on
    every evaluation. Indexing's parallel reverse pass made it differ in float32 rounding now and
    then, and the registered β by up to 0.009 between two runs of the same registration."""
    model = BodyModel("female")
    rng = np.random.default_rng(2)
    params = [torch.tensor(rng.normal(0, s, n), dtype=torch.float32, requires_grad=True)
              for n, s in ((3, 0.2), (69, 0.2), (3, 0.1), (10, 1.0))]
    with torch.no_grad():
        v0 = model(params[0][None], params[1][None], params[2][None], params[3]).vertices[0]
    match = torch.as_tensor(rng.integers(0, len(v0), 20000))
    scan = v0[match] + torch.as_tensor(rng.normal(0, 0.01, (20000, 3)), dtype=torch.float32)

    def gradient() -> torch.Tensor:
        for p in params:
            p.grad = None
        v = model(params[0][None], params[1][None], params[2][None], params[3]).vertices[0]
        n = vertex_normals(v, model.faces_t)
        d = ((scan - v.index_select(0, match)) * n.index_select(0, match)).sum(-1)
        e_s(d, d, 5.0).backward()
        return torch.cat([p.grad for p in params])

    first = gradient()
    assert all(torch.equal(gradient(), first) for _ in range(20))


def _clean_scan(tmp_path, seed: int, k: int):
    """Subject ``k`` of ``seed`` (men even, women odd) and its A-pose scan on the bench without
    noise: the SMPL body of its β under a uniform 4 mm layer, keypoints exact."""
    noise = PROFILES["clean"]
    gender = ("male", "female")[k % 2]
    model = BodyModel(gender)
    subject = make_subject(f"P{k}", gender, np.random.default_rng([seed, k, 0]), model, noise, SOURCE_V_OFFSET_M)
    write_scan(tmp_path, subject, studio_cameras(8, 1280, 720), noise, np.random.default_rng([seed, k, 1]))
    cams = read_studio_cameras(tmp_path / layout.CAMERAS_JSON)
    keypoints = tmp_path / layout.SCAN_KEYPOINTS_DIR
    kp3d = triangulate_keypoints(cams, [read_openpose_frame(keypoints / c.name / frame_name(0))[0] for c in cams])
    scan = read_mesh(tmp_path / layout.SCAN_PLY)
    return model, subject.betas, (np.asarray(scan.vertices), np.asarray(scan.vertex_normals), kp3d)


def _skeleton_error_m(model: BodyModel, betas: np.ndarray, truth: np.ndarray) -> float:
    """Mean distance [m] of the 24 T-pose joints of ``betas`` from those of ``truth``, pelvis-aligned."""
    J = model.J_regressor.cpu().numpy()
    ja, jb = J @ model.rest_vertices(betas), J @ model.rest_vertices(truth)
    return float(np.linalg.norm((ja - ja[0]) - (jb - jb[0]), axis=1).mean())


@pytest.mark.parametrize("k", [0, 1])
def test_the_registration_started_from_the_truth_stays_there(tmp_path, k):
    """Without noise the default registration, started from the true β, ends within 2 mm of its
    T-pose joints (measured 0.8 mm for the man, 0.5 mm for the woman); the paper's weighting, where
    scan points inside the model count 5 times, shrinks the man's body away from it (1.7 mm)."""
    model, truth, data = _clean_scan(tmp_path, 0, k)
    fit = register_shape(model, *data, betas_init=truth)
    err = _skeleton_error_m(model, fit.betas, truth)
    assert err <= 0.002, err
    if k == 0:
        paper = register_shape(model, *data, PAPER_REGISTRATION, betas_init=truth)
        assert _skeleton_error_m(model, paper.betas, truth) > err + 0.0005
