import numpy as np
import pytest
import torch

from emdb_core.body.model import BodyModel
from emdb_core.geometry.rotations import random_rotation
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.sensors.placement import SENSOR_NAMES
from emdb_core.sensors.virtual import anchor_frame, apply_offsets, to_frame


def test_anchor_frame_analytic():
    R = anchor_frame(torch.tensor([[0.0, 0.0, 2.0]]), torch.tensor([[1.0, 1.0, 0.5]]))[0]
    s = 2 ** -0.5
    assert torch.allclose(R[:, 0], torch.tensor([s, s, 0.0]))
    assert torch.allclose(R[:, 2], torch.tensor([0.0, 0.0, 1.0]))
    assert torch.allclose(R[:, 1], torch.tensor([-s, s, 0.0]))
    assert abs(torch.det(R).item() - 1) < 1e-6


def test_offsets_round_trip():
    rng = np.random.default_rng(0)
    R = torch.as_tensor(random_rotation(rng, np.pi, 12))
    p = torch.as_tensor(rng.normal(size=(12, 3)))
    v = torch.as_tensor(rng.normal(0, 0.03, (12, 3)))
    Q = torch.as_tensor(random_rotation(rng, 0.5, 12))
    ps, Rs = apply_offsets(p, R, v, Q)
    assert torch.allclose(ps, p + (R @ v[..., None])[..., 0]) and torch.allclose(Rs, R @ Q)
    pl, Rl = to_frame(ps, Rs, ps[0], Rs[0])
    assert torch.allclose(pl[0], torch.zeros(3, dtype=pl.dtype), atol=1e-12) and torch.allclose(
        Rl[0], torch.eye(3, dtype=Rl.dtype)
    )


def test_twelve_sensors_on_the_right_body_parts():
    model = BodyModel("neutral")
    bs = BodySensors(model)
    assert bs.names == list(SENSOR_NAMES) and len(bs.names) == 12
    p, R = bs.anchor_frames(np.zeros((1, 3)), np.zeros((1, 69)), np.zeros((1, 3)), None)
    pos = dict(zip(bs.names + ["source"], p[0].numpy()))
    assert pos["left_wrist"][0] > 0.5 and pos["right_wrist"][0] < -0.5
    assert pos["head"][1] > 0.5 and pos["back"][2] < -0.05 and pos["source"][2] < -0.05
    assert pos["left_lower_leg"][1] < pos["left_upper_leg"][1] < 0
    assert all(p_[1] > -0.9 for p_ in pos.values())  # none on the feet
    # normals point outwards: the back sensor's z axis looks backwards
    assert R[0, bs.names.index("back"), 2, 2] < -0.8
    # offsets move sensors by R~ v
    v = torch.zeros(13, 3)
    v[:, 2] = 0.02
    ps, _ = bs.sensors(np.zeros((1, 3)), np.zeros((1, 69)), np.zeros((1, 3)), None, v, torch.eye(3).repeat(13, 1, 1))
    assert torch.allclose((ps - p).norm(dim=-1), torch.full((1, 13), 0.02), atol=1e-6)


@pytest.mark.parametrize("gender", ["female", "male", "neutral"])
def test_each_sensor_turns_with_its_own_segment(gender):
    """A strapped sensor's skin patch lies on its segment: every anchor's one-ring is skinned mostly to
    the rule's parts. Turning the head (neck 29°, head 38°) turns no trunk or shoulder sensor by more
    than 5° (beside a seam of the skinning, a shoulder frame whose helper moved with the head turned
    by 37–102°). Swinging both arms 75° forward leaves the back and the source still and turns a
    shoulder sensor, on the collar's skin over the scapula, by less than half the arm's angle: the
    scapula follows about a third of the arm's elevation (the scapulohumeral rhythm, 2:1)."""
    from scipy.spatial.transform import Rotation

    from emdb_core.body.skeleton import JOINT
    from emdb_core.sensors.placement import SENSOR_RULES, SOURCE_RULE

    model = BodyModel(gender)
    bs = BodySensors(model)
    dominant = model.smpl.lbs_weights.numpy().argmax(axis=1)
    for rule, anchor in zip(SENSOR_RULES + (SOURCE_RULE,), bs.anchors, strict=True):
        assert set(dominant[np.r_[anchor.faces.ravel(), anchor.helper]]) <= {JOINT[p] for p in rule.parts}, rule.name
    poses = np.zeros((2, 69))
    poses[0, 3 * JOINT["neck"] - 3:3 * JOINT["neck"]] = [0.0, 0.5, 0.0]
    poses[0, 3 * JOINT["head"] - 3:3 * JOINT["head"]] = [0.3, 0.6, 0.0]
    for side in ("left", "right"):
        poses[1, 3 * JOINT[f"{side}_shoulder"] - 3:3 * JOINT[f"{side}_shoulder"]] = [1.3, 0.0, 0.0]
    _, R_rest = bs.anchor_frames(np.zeros((1, 3)), np.zeros((1, 69)), np.zeros((1, 3)), None)
    _, R_posed = bs.anchor_frames(np.zeros((2, 3)), poses, np.zeros((2, 3)), None)
    turned = Rotation.from_matrix((R_rest.transpose(-1, -2) @ R_posed).reshape(-1, 3, 3).double().numpy())
    turned_deg = dict(zip(bs.names + ["source"], np.degrees(turned.magnitude()).reshape(2, -1).T, strict=True))
    for name in ("back", "left_shoulder", "right_shoulder", "source"):
        assert turned_deg[name][0] < 5.0, (name, turned_deg[name])
    for name in ("back", "source"):
        assert turned_deg[name][1] < 5.0, (name, turned_deg[name])
    for side in ("left", "right"):
        assert 0 < turned_deg[f"{side}_shoulder"][1] < 0.5 * turned_deg[f"{side}_upper_arm"][1]
    assert turned_deg["head"][0] > 40 and turned_deg["left_upper_arm"][1] > 60  # the moved segments did turn
