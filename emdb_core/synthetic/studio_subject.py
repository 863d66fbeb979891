"""Per-subject studio data: the A-pose scan with per-view keypoints (shape registration) and the 3 s
body-calibration sequence (EM, studio SMPL registration, images of the source's tag), optionally
followed by the joint-centre movement in EM alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from emdb_core.atomic import atomic_write_json
from emdb_core.body.model import numpy_forward
from emdb_core.geometry.camera import invert_rigid, project, rigid
from emdb_core.geometry.mesh import vertex_normals
from emdb_core.geometry.rotations import aa_to_matrix, matrix_to_aa
from emdb_core.ingest import layout
from emdb_core.io.em_log import write_em_log
from emdb_core.io.openpose import write_openpose_frame
from emdb_core.io.studio import StudioCamera, write_mesh, write_studio_cameras
from emdb_core.synthetic.apriltag_recordings import SOURCE_TAG_ID, TAG_SIZE_M, RigTruth, TagImageWriter
from emdb_core.synthetic.em_errors import EMHardware
from emdb_core.synthetic.em_stream import em_log_from_world, sensor_poses
from emdb_core.synthetic.motion import BLEND_START_S, ProceduralMotion
from emdb_core.synthetic.profiles import NoiseProfile
from emdb_core.synthetic.subject import BodyTrack, Subject, body_track

CALIBRATION_EM_TIME_OF_FRAME0_S = 200.0
A_POSE_SHOULDER_RAD = 0.8


def write_scan(folder: Path, subject: Subject, cams: list[StudioCamera], noise: NoiseProfile,
               rng: np.random.Generator) -> None:
    """A-pose scan in minimal, tight clothing (body + a layer ``scan_cloth_m`` ± ``scan_cloth_spread_m``
    thick, varying with height, + noise, subdivided, feet on y = 0) and the OpenPose keypoints of
    each studio view."""
    body = np.zeros((1, 69))
    body[0, 3 * 15 + 2], body[0, 3 * 16 + 2] = -A_POSE_SHOULDER_RAD, A_POSE_SHOULDER_RAD  # joints 16, 17
    out = numpy_forward(subject.model, np.zeros((1, 3)), body, np.zeros((1, 3)), subject.betas)
    skin = subject.person.skin(out["vertices"][0], subject.model.faces)
    lift = np.array([0.0, -skin[:, 1].min(), 0.0])
    v = skin + lift
    normals = vertex_normals(v, subject.model.faces)
    cloth = noise.scan_cloth_m + noise.scan_cloth_spread_m * np.sin(v[:, 1] * 9)
    v_scan = v + normals * cloth[:, None] + rng.normal(0, noise.scan_noise_m, v.shape)
    write_mesh(folder / layout.SCAN_PLY, *trimesh.remesh.subdivide(v_scan, subject.model.faces))
    write_studio_cameras(folder / layout.CAMERAS_JSON, cams)
    kp3d = subject.person.keypoints(out["joints"] + lift, out["vertices"] + lift, out["rot_global"])[0]
    for cam in cams:
        p_cam = kp3d @ cam.T_cam_world[:3, :3].T + cam.T_cam_world[:3, 3]
        uv = project(cam.K, p_cam) + rng.normal(0, noise.kp_pixel_sigma, (25, 2))
        write_openpose_frame(
            folder / layout.SCAN_KEYPOINTS_DIR / cam.name, 0, [np.concatenate([uv, np.full((25, 1), 0.9)], 1)]
        )


def write_calibration(folder: Path, gt_path: Path, subject: Subject, cams: list[StudioCamera], rig: RigTruth,
                      seconds: float, fps: float, noise: NoiseProfile, hardware: EMHardware,
                      rng: np.random.Generator, movement_s: float = 0.0) -> None:
    """The body calibration in the studio: ``seconds`` filmed (EM, timecode-synced, the studio's SMPL
    registration with registration noise and images of the source's tag) of arm rotations after the
    clap; or, with ``movement_s`` > 0, of the joint-centre movement
    (:func:`~emdb_core.synthetic.motion.joint_centres`) that goes on for ``movement_s`` after the
    clap's preamble, recorded to its end by EM alone at the tracker's rate."""
    n = int(round(seconds * fps))
    t = np.arange(n) / fps
    t_em = t
    if movement_s > 0:
        grid = np.arange(int(round((BLEND_START_S + movement_s) * noise.em_rate_hz))) / noise.em_rate_hz
        t_em = np.unique(np.concatenate([t, grid[grid > t[-1] + 0.5 / noise.em_rate_hz]]))
    motion = ProceduralMotion("joint_centres" if movement_s > 0 else "arm_rotations", int(rng.integers(1 << 30)))
    track_em = body_track(subject, motion, t_em, np.zeros(2), 0.0)
    p_w, R_w = sensor_poses(subject, track_em, noise, rng, with_slip=False)
    log = em_log_from_world(p_w, R_w, t_em + CALIBRATION_EM_TIME_OF_FRAME0_S, subject.sensors.names,
                            noise.override(em_loss_enter=0.0), hardware, rng)
    write_em_log(folder / layout.EM_LOG, log)
    track = BodyTrack(track_em.poses_root[:n], track_em.poses_body[:n], track_em.trans[:n])  # the filmed part
    p_w, R_w = p_w[:n], R_w[:n]
    pose = np.concatenate([track.poses_root, track.poses_body], axis=1).reshape(n, 24, 3)
    jitter = aa_to_matrix(rng.normal(0, np.radians(noise.registration_sigma_deg), (n, 24, 3)))
    pose_reg = matrix_to_aa(jitter @ aa_to_matrix(pose)).reshape(n, 72)
    np.savez(folder / "registration.npz", poses_root=pose_reg[:, :3], poses_body=pose_reg[:, 3:],
             trans=track.trans, frame_times_s=t)
    T_tag0 = rigid(R_w[:, -1], p_w[:, -1]) @ invert_rigid(rig.M_source)
    images = TagImageWriter(folder / "source_tag", cams, rng)
    for i in range(n):
        images.write(i, [(SOURCE_TAG_ID, T_tag0[i])])
    atomic_write_json(gt_path, {"poses_root": track.poses_root.tolist(), "poses_body": track.poses_body.tolist(),
                                "trans": track.trans.tolist(), "T_world_tag0": T_tag0.reshape(n, 16).tolist()})
    atomic_write_json(folder / layout.META_JSON, {"fps": fps, "n_frames": n, "tag_size_m": TAG_SIZE_M,
                                             "em_time_of_frame0_s": CALIBRATION_EM_TIME_OF_FRAME0_S,
                                             "source_tag_id": SOURCE_TAG_ID, "sync": "LTC timecode"})
