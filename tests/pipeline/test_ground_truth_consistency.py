"""The hidden ground truth explains the raw data exactly when the noise is switched off."""

import json

import numpy as np
import pytest
import torch
from helpers import run_sim

from emdb_core.body.model import BodyModel
from emdb_core.geometry.camera import gl_to_cv_pose, invert_rigid
from emdb_core.io.em_log import read_em_log
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.io.record3d import R3DReader
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.sensors.virtual import to_frame


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return run_sim(tmp_path_factory.mktemp("clean"), profile="clean", sequences=1, seconds=4.0, width=80, height=60,
                   apriltag_seconds=1.0)


def test_clean_em_equals_virtual_sensors_of_ground_truth(clean):
    seq = next(clean.out.glob("P0/[0-9][0-9]_*"))
    gt = read_emdb_pickle(next((clean.gt_out / "P0" / seq.name).glob("*_data.pkl")))
    truth = json.loads((clean.gt_out / "P0" / "truth.json").read_text())
    seq_truth = json.loads((clean.gt_out / "P0" / seq.name / "truth.json").read_text())
    em = read_em_log(seq / "em.parquet")
    assert len(em.timestamp_s) == 12 * len(np.unique(em.timestamp_s))  # no packet loss
    sensors = BodySensors(BodyModel(gt["gender"]))
    v = np.concatenate([truth["v_offset"], [truth["source_v_offset"]]])
    Q = np.concatenate([truth["Q_offset"], [truth["source_Q_offset"]]])
    frames = np.arange(0, gt["n_frames"], 10)
    smpl = gt["smpl"]
    with torch.no_grad():
        p, R = sensors.sensors(smpl["poses_root"][frames], smpl["poses_body"][frames], smpl["trans"][frames],
                               smpl["betas"], v, Q)
        p_loc, R_loc = to_frame(p[:, :-1], R[:, :-1], p[:, -1], R[:, -1])
    t_em = frames / 30.0 + seq_truth["clock_offset_s"]
    for k, t in enumerate(t_em):
        sel = np.abs(em.timestamp_s - t) < 1e-6
        assert sel.sum() == 12
        order = np.argsort(em.sensor_id[sel])
        assert np.abs(em.p[sel][order] - p_loc[k].double().numpy()).max() < 1e-4  # float32 forward
    assert torch.all(R_loc.det() > 0.999)


def test_clean_arkit_poses_are_the_true_camera(clean):
    seq = next(clean.out.glob("P0/[0-9][0-9]_*"))
    gt = read_emdb_pickle(next((clean.gt_out / "P0" / seq.name).glob("*_data.pkl")))
    T_world_cam = gl_to_cv_pose(R3DReader(seq / "phone.r3d").meta.T_world_cam_gl)
    assert np.abs(invert_rigid(T_world_cam) - gt["camera"]["extrinsics"]).max() < 1e-6
    assert np.linalg.norm(T_world_cam[0, :3, 3]) < 1e-9  # ARKit's origin is the first phone pose


def test_paper_arkit_error_is_centimetres(sim):
    truths = sorted(sim.gt_out.glob("P0/[0-9][0-9]_*/truth.json"))
    assert len(truths) == 2
    for truth in truths:
        err = json.loads(truth.read_text())["arkit_position_error_m"]
        assert 0.005 < err < 0.06
    phone = json.loads((sim.gt_out / "P0" / "phone_tag_truth.json").read_text())
    assert np.asarray(phone["T_studio_phone_cv"]).shape == (30, 16)
