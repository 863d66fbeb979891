"""Writes a raw capture root (and the ground truth, apart) for N subjects x M sequences.

Raw layout (what the pipeline reads)::

    RAW/rig/apriltag_recording/{em.parquet, cameras.json, meta.json, images/cam*/%05d.jpg}
    RAW/P{k}/subject.json
    RAW/P{k}/studio/{cameras.json, scan.ply, scan_keypoints/cam*/000000000000_keypoints.json}
    RAW/P{k}/calibration/{em.parquet, registration.npz, meta.json, source_tag/cam*/%05d.jpg}
    RAW/P{k}/{seq}/{em.parquet, phone.r3d, audio.wav, keypoints/*.json, masks/%05d.png, meta.json}

Ground truth (only evaluation reads it)::

    GT/rig/truth.json                       source and tag offsets
    GT/P{k}/truth.json                      betas, skin-to-sensor offsets
    GT/P{k}/{seq}/P{k}_{seq}_data.pkl       EMDB release layout (world = the phone's ARKit frame)
    GT/P{k}/{seq}/truth.json                clock offset, true ARKit-vs-true poses
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.openpose import body25_from_body
from emdb_core.geometry.camera import cv_to_gl_pose, intrinsics, invert_rigid, project, rigid
from emdb_core.geometry.rotations import aa_to_matrix, look_at, random_rotation
from emdb_core.io.audio import write_wav
from emdb_core.io.emdb_pickle import emdb_record, write_emdb_pickle
from emdb_core.io.images import write_image
from emdb_core.io.openpose import write_openpose_frame
from emdb_core.io.record3d import R3DMeta, R3DWriter
from emdb_core.io.studio import write_mesh, write_studio_cameras
from emdb_core.render.scene import Environment, body_colours, render_view
from emdb_core.synthetic.capture import (TAG_SIZE_M, Subject, body_track, em_log_from_world, make_subject,
                                         sensor_poses, studio_cameras, tag_views, write_em, write_json)
from emdb_core.synthetic.motion import CLAP_S
from emdb_core.synthetic.profiles import PROFILES, NoiseProfile

STUDIO_ACTIVITIES = ("arm_rotations", "leg_raises", "jumps", "range_of_motion", "crouches")
WILD_ACTIVITIES = ("walk_loop", "jog_circle", "lunges", "stairs")
PHONE_HEIGHT_M = 1.35
AUDIO_RATE_HZ = 16000


@dataclass
class SimConfig:
    out: Path
    gt_out: Path
    subjects: int = 2
    sequences: int = 2
    seconds: float = 10.0
    width: int = 320
    height: int = 240
    fps: float = 30.0
    seed: int = 0
    profile: str = "paper"
    studio_cameras: int = 4
    studio_width: int = 1280
    studio_height: int = 720
    studio_fps: float = 10.0
    apriltag_seconds: float = 15.0
    calibration_seconds: float = 3.0
    overrides: dict = field(default_factory=dict)

    @property
    def noise(self) -> NoiseProfile:
        if self.profile not in PROFILES:
            raise ValueError(f"unknown profile {self.profile!r}; known: {sorted(PROFILES)}")
        return PROFILES[self.profile].override(**self.overrides)


def simulate(cfg: SimConfig) -> Iterator[str]:
    """Write the whole capture; yields a description of each unit of work as it completes."""
    models = {g: BodyModel(g) for g in ("male", "female")}
    cams = studio_cameras(cfg.studio_cameras, cfg.studio_width, cfg.studio_height)
    rig = write_rig_recording(cfg, cams, np.random.default_rng(cfg.seed + 1))
    yield "rig apriltag recording"
    for k in range(cfg.subjects):
        gender = "male" if k % 2 == 0 else "female"
        subject = make_subject(f"P{k}", gender, np.random.default_rng([cfg.seed, k]), models[gender])
        subject.v_offset[-1], subject.Q_offset[-1] = rig["v_source"], rig["Q_source"]
        write_subject_studio(cfg, subject, cams, np.random.default_rng([cfg.seed, k, 1]))
        yield f"{subject.name} studio scan and calibration"
        for s in range(cfg.sequences):
            studio = s == 0
            pool = STUDIO_ACTIVITIES if studio else WILD_ACTIVITIES
            activity = pool[(k + s) % len(pool)]
            name = f"seq{s:02d}_{activity}"
            write_sequence(cfg, subject, name, activity, "MVS" if studio else "outdoor",
                           np.random.default_rng([cfg.seed, k, 2, s]))
            yield f"{subject.name}/{name}"


# --- rig: Apriltag recording for the source offset -----------------------------------------

def write_rig_recording(cfg: SimConfig, cams, rng: np.random.Generator) -> dict:
    """Source + 5 tagged sensors moved by hand for ``apriltag_seconds``; returns the true source
    offset as the sensor-model offset of the source anchor."""
    noise = cfg.noise
    root = cfg.out / "rig" / "apriltag_recording"
    n = int(round(cfg.apriltag_seconds * cfg.studio_fps))
    t = np.arange(n) / cfg.studio_fps
    n_obj = 6  # 0 = source
    # true offsets: tag -> source origin (O_0) and sensor -> tag (O_s), sigma() of the supplementary
    R_o = random_rotation(rng, np.radians(20), n_obj)
    t_o = rng.normal(0, 0.02, (n_obj, 3))
    M = rigid(R_o, np.einsum("nij,nj->ni", R_o, t_o))
    centres = np.array([[0, 1.1, 0]]) + rng.normal(0, 0.15, (n_obj, 3)) * [1, 0.4, 1]
    T_tag = np.zeros((n, n_obj, 4, 4))
    for o in range(n_obj):
        w = rng.uniform(0.2, 0.6, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        pos = centres[o] + 0.12 * np.sin(np.outer(t, w) + ph)
        yaw = rng.uniform(0, 2 * np.pi) + 2 * np.pi * t / cfg.apriltag_seconds * rng.choice([-1, 1])
        tilt = 0.35 * np.sin(0.7 * t + ph[0])
        aa = np.stack([tilt, yaw, 0.2 * np.sin(0.5 * t + ph[1])], axis=1)
        R = aa_to_matrix(aa) @ np.diag([1.0, -1.0, -1.0])  # tag face (-z) looks outwards (horizontal)
        T_tag[:, o] = rigid(R, pos)
    T_source = T_tag[:, 0] @ M[0]
    T_sensor = T_tag[:, 1:] @ invert_rigid(M[1:])[None]
    T_loc = invert_rigid(T_source)[:, None] @ T_sensor
    p_loc = T_loc[..., :3, 3]
    R_loc = T_loc[..., :3, :3]
    from emdb_core.geometry.rotations import matrix_to_quat_wxyz
    from emdb_core.io.em_log import EMLog

    p_noisy = p_loc + rng.normal(0, noise.em_pos_sigma_m, p_loc.shape)
    R_noisy = aa_to_matrix(rng.normal(0, np.radians(noise.em_rot_sigma_deg) / np.sqrt(3), p_loc.shape)) @ R_loc
    ti, si = np.nonzero(np.ones(p_loc.shape[:2], bool))
    log = EMLog(t[ti] + 100.0, si.astype(np.int16), p_noisy[ti, si], matrix_to_quat_wxyz(R_noisy[ti, si]),
                [f"tagged_{i}" for i in range(1, n_obj)])
    write_em(root / "em.parquet", log)
    write_studio_cameras(root / "cameras.json", cams)
    for i in range(n):
        tag_views(root / "images", cams, [(o, T_tag[i, o]) for o in range(n_obj)], i, rng)
    write_json(root / "meta.json", {"fps": cfg.studio_fps, "n_frames": n, "tag_size_m": TAG_SIZE_M,
                                    "tag_ids": {"source": 0, **{f"tagged_{o}": o for o in range(1, n_obj)}},
                                    "em_time_of_frame0_s": 100.0, "sync": "timecode (LTC): EM and studio share frame times"})
    truth = {"R_tag_to_source": R_o[0].tolist(), "t_tag_to_source": t_o[0].tolist(),
             "R_sensor_to_tag": R_o[1:].tolist(), "t_sensor_to_tag": t_o[1:].tolist(),
             "T_world_tag": T_tag.reshape(n, n_obj, 16).tolist()}
    write_json(cfg.gt_out / "rig" / "truth.json", truth)
    # the source's offset on the body: a fixed strap pose above the lower-back skin
    return {"v_source": np.array([0.0, 0.0, 0.03]), "Q_source": random_rotation(rng, np.radians(10))}


# --- per subject: studio scan and the body calibration sequence ------------------------------

def write_subject_studio(cfg: SimConfig, subject: Subject, cams, rng: np.random.Generator) -> None:
    noise = cfg.noise
    base = cfg.out / subject.name
    write_json(base / "subject.json", {"name": subject.name, "gender": subject.gender,
                                       "sensor_names": subject.sensors.names})
    write_studio_cameras(base / "studio" / "cameras.json", cams)
    # A-pose scan: body + clothing layer + noise, subdivided
    body = np.zeros((1, 69))
    body[0, 3 * 15 + 2], body[0, 3 * 16 + 2] = -0.8, 0.8  # shoulders (joints 16, 17) down 45 deg
    out = numpy_forward(subject.model, np.zeros((1, 3)), body, np.zeros((1, 3)), subject.betas)
    v = out["vertices"][0]
    v[:, 1] -= v[:, 1].min()
    import trimesh

    mesh = trimesh.Trimesh(v, subject.model.faces, process=False)
    cloth = 0.006 + 0.008 * (np.sin(v[:, 1] * 9) > 0)
    v_scan = v + mesh.vertex_normals * cloth[:, None] + rng.normal(0, noise.scan_noise_m, v.shape)
    v_sub, f_sub = trimesh.remesh.subdivide(v_scan, subject.model.faces)
    write_mesh(base / "studio" / "scan.ply", v_sub, f_sub)
    kp3d = body25_from_body(out["joints"][0] + [0, -out["vertices"][0][:, 1].min(), 0], v)
    for cam in cams:
        p_cam = kp3d @ cam.T_cam_world[:3, :3].T + cam.T_cam_world[:3, 3]
        uv = project(cam.K, p_cam) + rng.normal(0, noise.kp_pixel_sigma, (25, 2))
        write_openpose_frame(base / "studio" / "scan_keypoints" / cam.name, 0,
                             [np.concatenate([uv, np.full((25, 1), 0.9)], axis=1)])
    # 3 s calibration: T-pose and arm raises in the studio, EM + studio registration + source tag
    n = int(round(cfg.calibration_seconds * cfg.studio_fps))
    t = np.arange(n) / cfg.studio_fps
    track = body_track(subject, "arm_rotations", t, int(rng.integers(1 << 30)), np.array([0.0, 0.0]), 0.0)
    p_w, R_w = sensor_poses(subject, track, noise, rng, with_slip=False)
    log = em_log_from_world(p_w, R_w, t + 200.0, subject.sensors.names, noise.override(em_loss_enter=0.0), rng)
    cal = base / "calibration"
    write_em(cal / "em.parquet", log)
    reg_noise = aa_to_matrix(rng.normal(0, np.radians(noise.registration_sigma_deg), (n, 24, 3)))
    from emdb_core.geometry.rotations import matrix_to_aa

    pose = np.concatenate([track.poses_root, track.poses_body], axis=1).reshape(n, 24, 3)
    pose_reg = matrix_to_aa(reg_noise @ aa_to_matrix(pose)).reshape(n, 72)
    np.savez(cal / "registration.npz", poses_root=pose_reg[:, :3], poses_body=pose_reg[:, 3:],
             trans=track.trans, betas=subject.betas, frame_times_s=t)
    # the source's tag = source pose composed with the inverse rig offset (truth in GT/rig)
    rig = _read_rig_truth(cfg)
    M0 = rigid(np.asarray(rig["R_tag_to_source"]), np.asarray(rig["R_tag_to_source"]) @ np.asarray(rig["t_tag_to_source"]))
    T_source = rigid(R_w[:, -1], p_w[:, -1])
    T_tag0 = T_source @ invert_rigid(M0)
    for i in range(n):
        tag_views(cal / "source_tag", cams, [(0, T_tag0[i])], i, rng)
    write_json(cal / "meta.json", {"fps": cfg.studio_fps, "n_frames": n, "em_time_of_frame0_s": 200.0,
                                   "tag_size_m": TAG_SIZE_M, "source_tag_id": 0})
    write_json(cfg.gt_out / subject.name / "truth.json", {
        "gender": subject.gender, "betas": subject.betas.tolist(), "sensor_names": subject.sensors.names,
        "v_offset": subject.v_offset[:-1].tolist(), "Q_offset": subject.Q_offset[:-1].tolist(),
        "source_v_offset": subject.v_offset[-1].tolist(), "source_Q_offset": subject.Q_offset[-1].tolist()})


def _read_rig_truth(cfg: SimConfig) -> dict:
    import json

    return json.loads((cfg.gt_out / "rig" / "truth.json").read_text())


# --- a phone sequence --------------------------------------------------------------------

def phone_trajectory(track_trans: np.ndarray, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """True OpenCV camera-to-world poses (T, 4, 4) of a hand-held phone that follows and slowly
    circles the subject, starting at the world origin."""
    centre = track_trans.copy()
    k = np.hanning(91)
    k /= k.sum()
    for c in (0, 2):
        centre[:, c] = np.convolve(np.pad(centre[:, c], 45, mode="edge"), k, mode="valid")
    phi = 0.6 * np.sin(2 * np.pi * t / max(t[-1], 1.0) * 0.5) * rng.choice([-1, 1])
    dist = 3.0 + 0.2 * np.sin(0.3 * t)
    eye = np.stack([centre[:, 0] + dist * np.sin(phi), 0.05 * np.sin(1.3 * t), centre[:, 2] + dist * np.cos(phi)], 1)
    eye -= eye[0]  # ARKit's world origin is where the phone started
    target = track_trans + rng.normal(0, 0.01, track_trans.shape)
    return np.stack([rigid(look_at(e, g), e) for e, g in zip(eye, target)])


def arkit_estimate(T_true: np.ndarray, fps: float, noise: NoiseProfile, rng: np.random.Generator) -> np.ndarray:
    """ARKit-like poses: smooth noise (~2 cm, < 1 deg) plus slow drift."""
    n = len(T_true)
    k = np.hanning(9)
    k /= np.sqrt((k ** 2).sum())
    smooth = lambda x: np.apply_along_axis(lambda c: np.convolve(c, k, mode="same"), 0, x)  # noqa: E731
    dp = smooth(rng.normal(0, noise.arkit_pos_sigma_m / np.sqrt(3), (n, 3)))
    drift = np.cumsum(rng.normal(0, noise.arkit_drift_m_per_s / np.sqrt(fps), (n, 3)), axis=0)
    dr = smooth(rng.normal(0, np.radians(noise.arkit_rot_sigma_deg) / np.sqrt(3), (n, 3)))
    T = T_true.copy()
    T[:, :3, :3] = aa_to_matrix(dr) @ T[:, :3, :3]
    T[:, :3, 3] += dp + drift
    return T


def write_sequence(cfg: SimConfig, subject: Subject, name: str, activity: str, location: str,
                   rng: np.random.Generator) -> None:
    noise = cfg.noise
    seq = cfg.out / subject.name / name
    gt = cfg.gt_out / subject.name / name
    n = int(round(cfg.seconds * cfg.fps))
    t = np.arange(n) / cfg.fps
    ground_y = -PHONE_HEIGHT_M
    origin = np.array([0.0, -3.0])
    seed = int(rng.integers(1 << 30))
    track = body_track(subject, activity, t, seed, origin, ground_y)
    # EM on its own clock and rate
    clock_offset = float(rng.uniform(5.0, 50.0))
    t_em_phone = np.arange(-0.5, cfg.seconds + 0.5, 1.0 / noise.em_rate_hz)
    em_track = body_track(subject, activity, t_em_phone, seed, origin, ground_y)
    p_w, R_w = sensor_poses(subject, em_track, noise, rng)
    write_em(seq / "em.parquet", em_log_from_world(p_w, R_w, t_em_phone + clock_offset, subject.sensors.names, noise, rng))
    # phone
    T_world_cam = phone_trajectory(track.trans, t, rng)
    T_arkit = arkit_estimate(T_world_cam, cfg.fps, noise, rng)
    W, H = cfg.width, cfg.height
    K = intrinsics(0.78 * W, 0.78 * W, (W - 1) / 2, (H - 1) / 2)
    dw, dh = min(W, 256), min(H, 192)
    body = numpy_forward(subject.model, track.poses_root, track.poses_body, track.trans, subject.betas)
    env = Environment(ground_y, origin, seed=seed % 97)
    colours = body_colours(subject.model.smpl.lbs_weights.numpy(), subject.model.rest_vertices(subject.betas), rng)
    writer = R3DWriter(seq / "phone.r3d")
    T_cam_world = invert_rigid(T_world_cam)
    kp25 = body25_from_body(body["joints"], body["vertices"])
    good = np.zeros(n, bool)
    bboxes = np.zeros((n, 4))
    for i in range(n):
        view = render_view(body["vertices"][i], subject.model.faces, colours, env, K, T_cam_world[i], W, H)
        depth, conf = _phone_depth(view.depth, view.mask, dw, dh, noise, rng)
        writer.add(view.rgb, depth, conf)
        write_image(seq / "masks" / f"{i:05d}.png", view.mask.astype(np.uint8) * 255)
        ys, xs = np.nonzero(view.mask)
        if len(xs) > 20:
            good[i] = True
            bboxes[i] = [xs.min(), ys.min(), xs.max(), ys.max()]
        _write_keypoints(seq / "keypoints", i, kp25[i], T_cam_world[i], K, W, H, view.mask, noise, rng)
    writer.close(R3DMeta(K, W, H, dw, dh, cfg.fps, cv_to_gl_pose(T_arkit)))
    # audio with the clap
    write_wav(seq / "audio.wav", _audio(cfg.seconds, CLAP_S, noise, rng), AUDIO_RATE_HZ)
    write_json(seq / "meta.json", {"subject": subject.name, "sequence": name, "activity": activity,
                                   "location": location, "fps": cfg.fps, "n_frames": n,
                                   "audio": "audio.wav", "em_log": "em.parquet", "phone": "phone.r3d"})
    # ground truth
    kp2d = project(K, np.einsum("nij,nkj->nki", T_cam_world[:, :3, :3], body["joints"]) + T_cam_world[:, None, :3, 3])
    rec = emdb_record(f"{subject.name}_{name}", subject.gender, track.poses_root, track.poses_body, track.trans,
                      subject.betas, K, T_cam_world, W, H, kp2d, good, bboxes)
    write_emdb_pickle(gt / f"{subject.name}_{name}_data.pkl", rec)
    write_json(gt / "truth.json", {"clock_offset_s": clock_offset, "clap_time_phone_s": CLAP_S,
                                   "clap_time_em_s": CLAP_S + clock_offset, "em_rate_hz": noise.em_rate_hz,
                                   "location": location, "activity": activity,
                                   "T_world_cam_arkit_error_m": float(np.linalg.norm(
                                       T_arkit[:, :3, 3] - T_world_cam[:, :3, 3], axis=1).mean())})


def _phone_depth(depth_full: np.ndarray, mask: np.ndarray, dw: int, dh: int, noise: NoiseProfile,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """LiDAR-like depth (dh, dw): nearest downsampling, noise growing with range, holes, 5 m range."""
    import cv2

    d = cv2.resize(depth_full, (dw, dh), interpolation=cv2.INTER_NEAREST).astype(np.float64)
    edges = cv2.resize(cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)),
                       (dw, dh), interpolation=cv2.INTER_NEAREST) > 0
    d = d * (1 + rng.normal(0, noise.depth_rel_sigma, d.shape)) + rng.normal(0, 0.003 * (noise.depth_rel_sigma > 0), d.shape)
    conf = np.full(d.shape, 2, np.uint8)
    conf[edges] = 1
    conf[d > 4.0] = 1
    holes = rng.random(d.shape) < noise.depth_hole_fraction
    holes = cv2.dilate(holes.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0 if holes.any() else holes
    far = ~np.isfinite(d) | (d > 5.0)
    d[holes | far] = 0.0
    conf[holes | far] = 0
    return d.astype(np.float32), conf


def _write_keypoints(folder: Path, i: int, kp3d: np.ndarray, T_cam_world: np.ndarray, K: np.ndarray, W: int, H: int,
                     mask: np.ndarray, noise: NoiseProfile, rng: np.random.Generator) -> None:
    p_cam = kp3d @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    uv = project(K, p_cam) + rng.normal(0, noise.kp_pixel_sigma, (25, 2))
    conf = rng.uniform(0.6, 0.95, 25)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H) & (p_cam[:, 2] > 0.1)
    out = rng.random(25) < noise.kp_outlier_rate
    uv[out] += rng.uniform(20, 60, (out.sum(), 2)) * rng.choice([-1, 1], (out.sum(), 2))
    conf[out] = rng.uniform(0.3, 0.7, out.sum())
    miss = (rng.random(25) < noise.kp_miss_rate) | ~inside
    kp = np.concatenate([uv, conf[:, None]], axis=1)
    kp[miss] = 0.0
    people = [kp]
    if rng.random() < noise.second_person_rate:
        other = kp.copy()
        other[:, :2] = (other[:, :2] - other[8, :2]) * 0.6 + rng.uniform([0, 0], [W, H])
        other[:, 2] *= 0.7
        other[miss] = 0.0
        people.insert(int(rng.integers(2)), other)
    write_openpose_frame(folder, i, people)


def _audio(seconds: float, clap_s: float, noise: NoiseProfile, rng: np.random.Generator) -> np.ndarray:
    n = int(seconds * AUDIO_RATE_HZ)
    x = np.convolve(rng.normal(0, noise.audio_noise, n), np.ones(8) / 8, mode="same") * 3
    i0 = int(round(clap_s * AUDIO_RATE_HZ))
    k = np.arange(int(0.04 * AUDIO_RATE_HZ))
    burst = rng.normal(0, 1, len(k)) * np.exp(-k / (0.006 * AUDIO_RATE_HZ)) * 0.8
    x[i0:i0 + len(k)] += burst[: max(0, n - i0)]
    return np.clip(x, -1, 1)
