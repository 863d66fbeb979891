import hashlib
import json
import zipfile

import lzfse
import numpy as np
import pytest
from helpers import run_sim

from emdb_core.calibration.apriltag_detection import TagDetector
from emdb_core.geometry.rotations import geodesic_deg
from emdb_core.io.audio import read_wav
from emdb_core.io.em_log import read_em_log
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.io.images import read_image, read_mask
from emdb_core.io.openpose import read_openpose_folder
from emdb_core.io.record3d import R3DReader
from emdb_core.io.studio import read_mesh, read_studio_cameras
from emdb_core.sync.clap import em_clap


def _digest(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _sequences(sim):
    return sorted(p.parent for p in sim.out.glob("P*/*/phone.r3d"))


def test_same_seed_gives_identical_bytes(sim, tmp_path):
    again = run_sim(tmp_path)
    a, b = _digest(sim.out.parent), _digest(again.out.parent)
    assert len(a) > 100 and a == b


def test_every_sequence_file_parses(sim):
    seqs = _sequences(sim)
    assert [s.name for s in seqs] == ["00_arm_rotations", "01_jog_circle"]
    for seq in seqs:
        meta = json.loads((seq / "meta.json").read_text())
        r3d = R3DReader(seq / "phone.r3d")
        n = meta["n_frames"]
        assert r3d.n_frames == n == 150 and (r3d.meta.width, r3d.meta.height) == (160, 120)
        with zipfile.ZipFile(seq / "phone.r3d") as z:
            names = set(z.namelist())
            assert {"metadata", "rgbd/0.jpg", "rgbd/0.depth", "rgbd/0.conf"} <= names
            raw = lzfse.decompress(z.read("rgbd/3.depth"))
        depth = r3d.depth(3)
        assert np.array_equal(np.frombuffer(raw, np.float32).reshape(depth.shape), depth)
        assert 0.5 < np.median(depth[depth > 0]) < 5.0
        assert set(np.unique(r3d.confidence(3))) <= {0, 1, 2}
        rgb = r3d.rgb(3)
        assert rgb.shape == (120, 160, 3) and rgb.std() > 10  # textured, not flat
        kps = read_openpose_folder(seq / "keypoints", n)
        assert sum(len(k) >= 1 for k in kps) == n
        assert all(len(k) in (1, 2) for k in kps)  # a bystander in runs of frames, at most
        masks = [read_mask(seq / "masks" / f"{i:05d}.png", (120, 160)) for i in range(0, n, 30)]
        assert all(m.sum() > 50 for m in masks)
        em = read_em_log(seq / "em.parquet")
        assert len(em.sensor_names) == 12
        audio, rate = read_wav(seq / "audio.wav")
        assert rate == 16000 and abs(len(audio) / rate - 5.0) < 1e-3


def test_keypoints_match_ground_truth_projection(sim):
    seq = _sequences(sim)[0]
    gt = read_emdb_pickle(next(sim.gt_out.glob(f"P0/{seq.name}/*_data.pkl")))
    assert gt["smpl"]["poses_body"].shape == (150, 69) and gt["camera"]["extrinsics"].shape == (150, 4, 4)
    assert gt["kp2d"].shape == (150, 24, 2) and gt["good_frames_mask"].dtype == bool
    kps = read_openpose_folder(seq / "keypoints", 150)
    # BODY_25 neck (1) is SMPL joint 12, r-wrist (4) is joint 21
    err = []
    for i, people in enumerate(kps):
        best = min(people, key=lambda p: np.abs(p[1, :2] - gt["kp2d"][i, 12]).sum())
        if best[1, 2] > 0.5:
            err.append(np.linalg.norm(best[1, :2] - gt["kp2d"][i, 12]))
    assert np.median(err) < 4.0  # pixel noise sigma 2 px


def test_em_packet_loss_is_bursty_and_partial(sim):
    em = read_em_log(_sequences(sim)[1] / "em.parquet")
    expected = int(round(6.0 * 60)) * 12
    loss = 1 - len(em.timestamp_s) / expected
    assert 0.002 < loss < 0.1


def test_clap_at_recorded_time_in_audio_and_em(sim):
    for seq in _sequences(sim):
        truth = json.loads((sim.gt_out / "P0" / seq.name / "truth.json").read_text())
        audio, rate = read_wav(seq / "audio.wav")
        env = np.convolve(np.abs(audio), np.ones(32) / 32, mode="same")
        onset = np.argmax(env > 0.5 * env.max()) / rate
        assert abs(onset - truth["clap_time_phone_s"]) < 0.005
        em_time = em_clap(read_em_log(seq / "em.parquet")).time_s
        assert abs(em_time - truth["clap_time_em_s"]) < 0.005


def test_apriltags_found_with_accurate_pose(sim):
    root = sim.out / "rig" / "apriltag_recording"
    cams = read_studio_cameras(root / "cameras.json")
    meta = json.loads((root / "meta.json").read_text())
    truth = json.loads((sim.gt_out / "rig" / "truth.json").read_text())
    T_world_tag = np.asarray(truth["T_world_tag"]).reshape(meta["n_frames"], -1, 4, 4)
    assert T_world_tag.shape[1] == 6
    pos, ang, found, unknown = [], [], set(), 0
    with TagDetector() as det:
        for cam in cams:
            for i in range(meta["n_frames"]):
                img = read_image(root / "images" / cam.name / f"{i:05d}.jpg", gray=True)
                for d in det.detect(img, cam.K, meta["tag_size_m"]):
                    if d.tag_id >= T_world_tag.shape[1]:  # a false detection: tracking keeps known ids only
                        unknown += 1
                        continue
                    T = cam.T_cam_world @ T_world_tag[i, d.tag_id]
                    R_cam_tag, t_cam_tag = d.poses[0]  # the best IPPE solution
                    pos.append(np.linalg.norm(t_cam_tag - T[:3, 3]) * 1000)
                    ang.append(geodesic_deg(R_cam_tag, T[:3, :3]))
                    found.add(d.tag_id)
    assert found == set(range(6)) and unknown <= 0.01 * len(pos)
    assert np.median(pos) < 2.0 and np.median(ang) < 0.5, (np.median(pos), np.median(ang))


def test_studio_data_parses(sim):
    studio = sim.out / "P0" / "studio"
    cams = read_studio_cameras(studio / "cameras.json")
    assert len(cams) == 4
    scan = read_mesh(studio / "scan.ply")
    assert len(scan.vertices) > 20000 and 1.4 < np.ptp(scan.vertices[:, 1]) < 2.1
    kps = read_openpose_folder(studio / "scan_keypoints" / "cam0", 1)
    assert len(kps[0]) == 1
    cal = np.load(sim.out / "P0" / "calibration" / "registration.npz")
    assert cal["poses_body"].shape == (30, 69)
    assert read_em_log(sim.out / "P0" / "calibration" / "em.parquet").p.shape[0] == 30 * 12
    poses = json.loads((sim.out / "P0" / "phone_tag" / "arkit_poses.json").read_text())["poses"]
    assert np.asarray(poses).shape == (30, 7)
    assert len(list((sim.out / "P0" / "phone_tag" / "images").glob("cam*/*.jpg"))) == 4 * 30


def test_unknown_profile_and_parameter_rejected(tmp_path):
    from emdb_core.synthetic.simulate import SimConfig

    with pytest.raises(ValueError, match="unknown profile"):
        _ = SimConfig(out=tmp_path, gt_out=tmp_path, profile="nope").noise
    with pytest.raises(ValueError, match="unknown noise parameters"):
        _ = SimConfig(out=tmp_path, gt_out=tmp_path, overrides={"bogus": 1.0}).noise
