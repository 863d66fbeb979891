"""One simulated phone sequence: EM on its own clock, the phone's RGB-D (Record3D), masks,
OpenPose keypoints, audio, and the ground truth in the EMDB release layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from emdb_core.atomic import atomic_write_json
from emdb_core.body.model import numpy_forward
from emdb_core.geometry.camera import cv_to_gl_pose, intrinsics, invert_rigid, project
from emdb_core.ingest import layout
from emdb_core.io.audio import write_wav
from emdb_core.io.em_log import write_em_log
from emdb_core.io.emdb_pickle import emdb_record, pickle_name, write_emdb_pickle
from emdb_core.io.images import write_image
from emdb_core.io.record3d import R3DMeta, R3DWriter
from emdb_core.render.scene import Environment, body_colours, render_view
from emdb_core.synthetic.em_errors import EMHardware
from emdb_core.synthetic.em_stream import em_log_from_world, sensor_poses
from emdb_core.synthetic.motion import CLAP_S
from emdb_core.synthetic.phone import (
    AUDIO_RATE_HZ,
    DetectorErrors,
    LidarError,
    arkit_estimate,
    clap_audio,
    lidar_depth,
    phone_trajectory,
    write_keypoints,
)
from emdb_core.synthetic.profiles import NoiseProfile
from emdb_core.synthetic.subject import MotionSource, Subject, body_track

PHONE_HEIGHT_M = 1.35  # the ground lies this far below ARKit's origin
START_XZ = np.array([0.0, -3.0])  # the subject starts 3 m in front of the phone, facing it
EM_MARGIN_S = 0.5  # the EM recording starts earlier and ends later than the video


def write_sequence(seq: Path, gt: Path, subject: Subject, name: str, motion: MotionSource, activity: str,
                   location: str, seconds: float, fps: float, width: int, height: int, noise: NoiseProfile,
                   hardware: EMHardware, rng: np.random.Generator) -> None:
    """``motion`` for ``seconds`` [s]; ``activity`` labels it in the metadata."""
    n = int(round(seconds * fps))
    t = np.arange(n) / fps
    ground_y = -PHONE_HEIGHT_M
    seed = int(rng.integers(1 << 30))
    track = body_track(subject, motion, t, START_XZ, ground_y)
    clock_offset = float(rng.uniform(5.0, 50.0))
    phase = rng.uniform(0, 1.0 / noise.em_rate_hz) if noise.em_random_phase else 0.0
    t_em_phone = np.arange(-EM_MARGIN_S, seconds + EM_MARGIN_S, 1.0 / noise.em_rate_hz) + phase
    p_w, R_w = sensor_poses(subject, body_track(subject, motion, t_em_phone, START_XZ, ground_y), noise, rng)
    write_em_log(seq / layout.EM_LOG, em_log_from_world(p_w, R_w, t_em_phone + clock_offset, subject.sensors.names,
                                                       noise, hardware, rng))
    T_world_cam = phone_trajectory(track.trans, t, noise, rng)
    T_arkit = arkit_estimate(T_world_cam, fps, noise, rng)
    T_cam_world = invert_rigid(T_world_cam)
    K = intrinsics(0.78 * width, 0.78 * width, (width - 1) / 2, (height - 1) / 2)
    dw, dh = min(width, 256), min(height, 192)
    body = numpy_forward(subject.model, track.poses_root, track.poses_body, track.trans, subject.betas)
    env = Environment(ground_y, START_XZ, seed=seed % 97)
    colours = body_colours(
        subject.model.smpl.lbs_weights.cpu().numpy(), subject.model.rest_vertices(subject.betas), rng
    )
    kp25 = subject.person.keypoints(body["joints"], body["vertices"], body["rot_global"])
    detector = DetectorErrors.draw(t, noise, rng)
    depth_error = LidarError(noise, rng)
    good = np.zeros(n, bool)
    bboxes = np.zeros((n, 4))
    with R3DWriter(seq / layout.PHONE_R3D) as writer:
        for i in range(n):
            dressed = subject.person.clothed(body["vertices"][i], subject.model.faces, t[i])
            view = render_view(dressed, subject.model.faces, colours, env, K, T_cam_world[i], width, height)
            writer.add(view.rgb, *lidar_depth(view.depth, view.mask, dw, dh, depth_error(dw, dh, t[i]), noise, rng))
            write_image(seq / layout.MASKS_DIR / layout.mask_name(i), view.mask.astype(np.uint8) * 255)
            ys, xs = np.nonzero(view.mask)
            if len(xs) > 20:
                good[i] = True
                bboxes[i] = [xs.min(), ys.min(), xs.max(), ys.max()]
            write_keypoints(seq / layout.KEYPOINTS_DIR, i, kp25[i], T_cam_world[i], K, width, height, detector)
        writer.close(R3DMeta(K, width, height, dw, dh, fps, cv_to_gl_pose(T_arkit)))
    write_wav(seq / layout.AUDIO_WAV, clap_audio(seconds, CLAP_S, noise, rng), AUDIO_RATE_HZ)
    atomic_write_json(seq / layout.META_JSON, {"subject": subject.name, "sequence": name, "activity": activity,
                                          "location": location, "fps": fps, "n_frames": n})
    kp2d = project(K, np.einsum("nij,nkj->nki", T_cam_world[:, :3, :3], body["joints"]) + T_cam_world[:, None, :3, 3])
    write_emdb_pickle(gt / pickle_name(f"{subject.name}_{name}"), emdb_record(
        f"{subject.name}_{name}", subject.gender, track.poses_root, track.poses_body, track.trans, subject.betas,
        K, T_cam_world, width, height, kp2d, good, bboxes))
    atomic_write_json(gt / "truth.json", {
        "clock_offset_s": clock_offset, "clap_time_phone_s": CLAP_S, "clap_time_em_s": CLAP_S + clock_offset,
        "em_rate_hz": noise.em_rate_hz, "location": location, "activity": activity,
        "arkit_position_error_m": float(np.linalg.norm(T_arkit[:, :3, 3] - T_world_cam[:, :3, 3], axis=1).mean()),
        "T_world_cam_arkit_cv": T_arkit.reshape(n, 16).tolist()})
