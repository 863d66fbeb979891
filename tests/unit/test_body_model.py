import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse
import torch
import trimesh

from emdb_core.body import procedural
from emdb_core.body.model import BodyModel, model_version, smpl_files
from emdb_core.body.model_files import ModelFileError, load_model_dict, write_model_pkl
from emdb_core.body.openpose import body25_from_body


@pytest.fixture(scope="module")
def model():
    return BodyModel("neutral")


def _random_pose(rng, B):
    return rng.normal(0, 0.4, (B, 3)), rng.normal(0, 0.3, (B, 69)), rng.normal(0, 1, (B, 3)), rng.normal(0, 1, 10)


def test_procedural_mesh_is_smpl_sized_closed_genus0(model):
    assert model.num_vertices == procedural.NUM_VERTICES == 6890
    assert model.faces.shape == (13776, 3)
    mesh = trimesh.Trimesh(model.smpl.v_template.numpy(), model.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.euler_number == 2
    assert 0.04 < mesh.volume < 0.1  # m^3, an adult body
    assert model.smpl.parents.tolist()[1:] == [
        0,
        0,
        0,
        1,
        2,
        3,
        4,
        5,
        6,
        7,
        8,
        9,
        9,
        9,
        12,
        13,
        14,
        16,
        17,
        18,
        19,
        20,
        21,
    ]


def test_dense_and_sparse_forward_agree(model):
    rng = np.random.default_rng(0)
    pr, pb, tr, be = _random_pose(rng, 16)
    dense = model(pr, pb, tr, be)
    ids = rng.choice(model.num_vertices, 200, replace=False)
    sparse = model.forward_sparse(pr, pb, tr, be, ids)
    assert (dense.vertices[:, ids] - sparse.vertices).abs().max().item() < 1e-6
    assert (dense.joints - sparse.joints).abs().max().item() < 1e-6
    assert torch.allclose(dense.rot_global, sparse.rot_global, atol=1e-6)


def test_joints_are_the_rest_joints_carried_through_the_chain(model):
    """smplx's joints (the public EMDB code's): J_regressor on the shaped rest mesh, each bone then
    turned by its parent's global rotation, plus trans; not the regressor on the posed mesh."""
    rng = np.random.default_rng(1)
    root, body, trans, betas = _random_pose(rng, 4)
    out = model(root, body, trans, betas)
    d = load_model_dict(model.path)
    J_reg, parents = d["J_regressor"].toarray(), d["kintree_table"][0].astype(int)
    J_rest = J_reg @ (d["v_template"] + d["shapedirs"] @ betas)
    R = out.rot_global.double().numpy()
    expect = np.zeros((4, 24, 3))
    expect[:, 0] = J_rest[0] + trans
    for j in range(1, 24):
        p = parents[j]
        expect[:, j] = expect[:, p] + np.einsum("bij,j->bi", R[:, p], J_rest[j] - J_rest[p])
    assert np.abs(expect - out.joints.double().numpy()).max() < 1e-5
    on_posed = np.einsum("jv,bvc->bjc", J_reg, out.vertices.double().numpy())
    assert np.abs(on_posed - expect).max() > 1e-3  # the two conventions differ by millimetres


def test_rest_joints_match_designed_skeleton(model):
    J = model.J_regressor.numpy() @ model.smpl.v_template.numpy()
    assert np.linalg.norm(J[0]) < 1e-3  # pelvis at the origin
    assert J[16, 0] > 0.1 and J[17, 0] < -0.1  # body's left on +x
    assert J[15, 1] - J[7, 1] > 1.3  # head above ankles by > 1.3 m


def test_global_rotation_chain(model):
    pb = np.zeros((1, 69))
    pb[0, 3 * 17 + 1] = np.pi / 2  # left elbow (joint 18) about y
    out = model(np.zeros((1, 3)), pb, np.zeros((1, 3)))
    R = out.rot_global[0].double().numpy()
    assert np.allclose(R[18], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-6)
    assert np.allclose(R[20], R[18], atol=1e-6)  # the wrist inherits it
    assert np.allclose(R[16], np.eye(3), atol=1e-6)


def test_shape_directions_have_named_effects(model):
    base = model.rest_vertices()
    tall = model.rest_vertices(np.eye(10)[0] * 2)
    def height(v):
        return v[:, 1].max() - v[:, 1].min()

    assert height(tall) - height(base) > 0.08  # stature: +2 units ~ +9 %
    wide = model.rest_vertices(np.eye(10)[5] * 2)
    J = model.J_regressor.numpy()
    assert (J @ wide)[16, 0] - (J @ base)[16, 0] > 0.01  # shoulder width moves the shoulder joint out
    girth = model.rest_vertices(np.eye(10)[1] * 2)
    assert trimesh.Trimesh(girth, model.faces).volume > 1.15 * trimesh.Trimesh(base, model.faces).volume


def test_genders_differ():
    m, f = BodyModel("male"), BodyModel("female")
    Jm = m.J_regressor.numpy() @ m.smpl.v_template.numpy()
    Jf = f.J_regressor.numpy() @ f.smpl.v_template.numpy()
    assert Jm[16, 0] - Jm[17, 0] > Jf[16, 0] - Jf[17, 0] + 0.02  # broader shoulders
    assert Jf[1, 0] - Jf[2, 0] > Jm[1, 0] - Jm[2, 0]  # wider hips


class _FakeCh:
    """Pickles like chumpy's Ch: a class from module 'chumpy.ch' whose state holds 'x'."""

    def __init__(self, x):
        self.x = x

    def __reduce__(self):
        return (_fake_ch_new, (), {"x": self.x, "_dirty_vars": set()})


def _fake_ch_new():
    return _FakeCh.__new__(_FakeCh)


def test_chumpy_pickle_and_npz_load_through_smplx(model, tmp_path, monkeypatch):
    data = load_model_dict(model.path)
    fake = types.ModuleType("chumpy.ch")
    _FakeCh.__module__, _FakeCh.__qualname__ = "chumpy.ch", "Ch"
    _fake_ch_new.__module__ = "chumpy.ch"
    fake.Ch, fake._fake_ch_new = _FakeCh, _fake_ch_new
    monkeypatch.setitem(sys.modules, "chumpy", types.ModuleType("chumpy"))
    monkeypatch.setitem(sys.modules, "chumpy.ch", fake)
    legacy = dict(data)
    for key in ("v_template", "shapedirs", "posedirs", "weights"):
        legacy[key] = _FakeCh(np.asarray(data[key]))
    smpl_dir = tmp_path / "smpl"
    smpl_dir.mkdir()
    with open(smpl_dir / "SMPL_NEUTRAL.pkl", "wb") as fh:
        pickle.dump(legacy, fh, protocol=2)
    monkeypatch.delitem(sys.modules, "chumpy.ch")
    monkeypatch.delitem(sys.modules, "chumpy")
    with pytest.raises(ModuleNotFoundError):
        pickle.load(open(smpl_dir / "SMPL_NEUTRAL.pkl", "rb"))  # plain pickle needs chumpy
    np.savez(tmp_path / "SMPL_MALE.npz", **{k: v.toarray() if scipy.sparse.issparse(v) else v for k, v in data.items()})
    from_pkl = BodyModel("neutral", tmp_path)
    from_npz = BodyModel("male", tmp_path)
    assert from_pkl.source == "smpl" and from_pkl.path.suffix == ".pkl" and from_npz.path.suffix == ".npz"
    rng = np.random.default_rng(2)
    args = _random_pose(rng, 3)
    ref = model(*args).vertices
    assert (from_pkl(*args).vertices - ref).abs().max() < 1e-6
    assert (from_npz(*args).vertices - ref).abs().max() < 1e-6


def test_bad_model_file_is_named(tmp_path):
    bad = tmp_path / "SMPL_NEUTRAL.pkl"
    bad.write_bytes(b"not a pickle")
    with pytest.raises(ModelFileError, match="SMPL_NEUTRAL.pkl"):
        BodyModel("neutral", tmp_path)
    with pytest.raises(ModelFileError, match="no SMPL file for gender 'female'"):
        BodyModel("female", tmp_path)


def test_a_model_folder_is_versioned_by_content_and_a_bad_one_refused(model, tmp_path):
    hint = r"smpl\.is\.tue\.mpg\.de"
    with pytest.raises(ModelFileError, match=rf"missing: SMPL folder not found .*{hint}"):
        smpl_files(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelFileError, match=rf"empty: no SMPL model file \(looked for SMPL_NEUTRAL.pkl.*{hint}"):
        model_version(tmp_path / "empty")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "SMPL_MALE.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ModelFileError, match=rf"SMPL_MALE.pkl: cannot read body model.*{hint}"):
        model_version(bad)
    data = load_model_dict(model.path)
    for name in ("a", "b", "c"):  # male and female only, as some SMPL releases ship
        for gender in ("male", "female"):
            scale = 1.01 if name == "c" and gender == "female" else 1.0
            write_model_pkl(
                tmp_path / name / f"SMPL_{gender.upper()}.pkl", {**data, "v_template": scale * data["v_template"]}
            )
    assert set(smpl_files(tmp_path / "a")) == {"male", "female"}
    assert model_version(tmp_path / "a") == model_version(tmp_path / "b") != model_version(tmp_path / "c")
    assert (
        model_version(tmp_path / "a").startswith("smpl-")
        and model_version(None) == f"procedural-v{procedural.GENERATOR_VERSION}"
    )
    assert BodyModel("female", tmp_path / "c").describe().startswith("smpl SMPL_FEMALE.pkl (sha256 ")


def test_body25_landmarks(model):
    out = model(np.zeros((1, 3)), np.zeros((1, 69)), np.zeros((1, 3)))
    kp = body25_from_body(out.joints.double().numpy(), out.vertices.double().numpy())[0]
    assert kp.shape == (25, 3)
    assert kp[0, 2] > kp[1, 2] + 0.05  # nose in front of the neck (facing +z)
    assert kp[0, 1] > kp[1, 1]  # nose above neck
    assert kp[16, 0] > 0 > kp[15, 0]  # left eye on +x
    assert kp[19, 2] > kp[21, 2] + 0.15  # big toe ahead of heel
    assert abs(kp[21, 1] - kp[24, 1]) < 0.01  # heels level
