"""Shared pieces of the simulator: the subject (body + sensors), motion to SMPL with foot contact,
EM streams, and Apriltag views."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from emdb_core.atomic import atomic_write_bytes
from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.openpose import BODY25_VERTEX_IDS
from emdb_core.geometry.camera import rigid
from emdb_core.geometry.rotations import aa_to_matrix, matrix_to_quat_wxyz, random_rotation
from emdb_core.io.em_log import EMLog, write_em_log
from emdb_core.io.images import write_image
from emdb_core.io.studio import StudioCamera
from emdb_core.render.apriltags import render_tags
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.sensors.virtual import to_frame
from emdb_core.synthetic.motion import sequence_motion, to_smpl
from emdb_core.synthetic.profiles import NoiseProfile

TAG_SIZE_M = 0.08


def write_json(path: Path, doc: dict) -> None:
    atomic_write_bytes(path, json.dumps(doc, indent=1).encode())


@dataclass
class Subject:
    """A simulated participant: body model, shape and true skin-to-sensor offsets.
    ``v_offset`` (S+1, 3) [m] and ``Q_offset`` (S+1, 3, 3); the last row is the EM source."""

    name: str
    gender: str
    betas: np.ndarray
    model: BodyModel
    sensors: BodySensors
    v_offset: np.ndarray
    Q_offset: np.ndarray


def make_subject(name: str, gender: str, rng: np.random.Generator, model: BodyModel) -> Subject:
    sensors = BodySensors(model)
    n = len(sensors.anchors)
    v = np.zeros((n, 3))
    v[:, 2] = rng.uniform(0.015, 0.03, n)  # through the clothing, along the normal
    v[:, :2] = rng.normal(0, 0.005, (n, 2))
    Q = random_rotation(rng, np.radians(25), n)
    return Subject(name, gender, rng.normal(0, 0.8, 10).clip(-2, 2), model, sensors, v, Q)


@dataclass
class BodyTrack:
    """SMPL parameters at given times: poses_root (T, 3), poses_body (T, 69), trans (T, 3)."""

    poses_root: np.ndarray
    poses_body: np.ndarray
    trans: np.ndarray


def body_track(subject: Subject, activity: str, t: np.ndarray, seed: int, origin: np.ndarray,
               ground_y: float) -> BodyTrack:
    """Motion of ``activity`` at times ``t`` placed at ``origin`` (x, z) on a ground at ``ground_y``;
    the root height keeps the lowest foot point on the ground (plus jump lift)."""
    m = sequence_motion(activity, t, np.random.default_rng(seed))
    body, root = to_smpl(m)
    zero = np.zeros((len(t), 3))
    out = numpy_forward(subject.model, root, body, zero, subject.betas)
    foot = np.concatenate([out["vertices"][:, BODY25_VERTEX_IDS[-6:], 1], out["joints"][:, [7, 8, 10, 11], 1]], axis=1)
    y = ground_y + m.ground + m.lift - foot.min(axis=1)
    trans = np.stack([origin[0] + m.xz[:, 0], y, origin[1] + m.xz[:, 1]], axis=1)
    return BodyTrack(root, body, trans)


def slip(rng: np.random.Generator, n: int, n_sensors: int, amount: float) -> np.ndarray:
    """Slow random-walk drift (n, n_sensors, 3), zero at the start, RMS ``amount`` at the end."""
    steps = rng.normal(0, 1, (n, n_sensors, 3))
    walk = np.cumsum(steps, axis=0)
    kernel = np.hanning(61)
    kernel /= kernel.sum()
    walk = np.apply_along_axis(lambda x: np.convolve(x, kernel, mode="same"), 0, walk)
    walk -= walk[:1]
    return walk / max(np.sqrt(n), 1.0) * amount


def sensor_poses(subject: Subject, track: BodyTrack, noise: NoiseProfile, rng: np.random.Generator,
                 with_slip: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """World poses of the 12 sensors + source: p (T, S+1, 3), R (T, S+1, 3, 3)."""
    T = len(track.trans)
    n = len(subject.v_offset)
    v = subject.v_offset[None].repeat(T, 0)
    Q = subject.Q_offset[None].repeat(T, 0)
    if with_slip:
        v = v + slip(rng, T, n, noise.em_slip_m)
        Q = aa_to_matrix(slip(rng, T, n, np.radians(noise.em_slip_deg))) @ Q
        v[:, -1], Q[:, -1] = subject.v_offset[-1], subject.Q_offset[-1]  # the source is rigidly strapped
    with torch.no_grad():
        p, R = subject.sensors.sensors(track.poses_root, track.poses_body, track.trans, subject.betas, v, Q)
    return p.double().numpy(), R.double().numpy()


def em_log_from_world(p_world: np.ndarray, R_world: np.ndarray, t_em: np.ndarray, names: list[str],
                      noise: NoiseProfile, rng: np.random.Generator) -> EMLog:
    """EM measurements relative to the source (last entry) with noise and burst packet loss."""
    p_loc, R_loc = to_frame(torch.as_tensor(p_world[:, :-1]), torch.as_tensor(R_world[:, :-1]),
                            torch.as_tensor(p_world[:, -1]), torch.as_tensor(R_world[:, -1]))
    p_loc, R_loc = p_loc.numpy(), R_loc.numpy()
    T, S = p_loc.shape[:2]
    p_loc = p_loc + rng.normal(0, noise.em_pos_sigma_m, p_loc.shape)
    if noise.em_rot_sigma_deg > 0:
        R_loc = aa_to_matrix(rng.normal(0, np.radians(noise.em_rot_sigma_deg) / np.sqrt(3), (T, S, 3))) @ R_loc
    keep = np.ones((T, S), bool)
    bad = np.zeros(S, bool)
    for i in range(T):
        u = rng.random(S)
        bad = np.where(bad, u > noise.em_loss_leave, u < noise.em_loss_enter)
        keep[i] = ~bad
    ti, si = np.nonzero(keep)
    q = matrix_to_quat_wxyz(R_loc[ti, si])
    quality = np.clip(1.0 - np.linalg.norm(p_loc[ti, si], axis=1) / 5.0, 0.0, 1.0)
    return EMLog(t_em[ti], si.astype(np.int16), p_loc[ti, si], q, names, quality.astype(np.float32))


def write_em(path: Path, log: EMLog) -> None:
    write_em_log(path, log)


def studio_cameras(n: int, width: int, height: int, radius: float = 1.5) -> list[StudioCamera]:
    """``n`` OpenCV cameras on a circle around the studio origin (y up, ground y = 0)."""
    from emdb_core.geometry.rotations import look_at

    K = np.array([[1.1 * width * 0.78, 0, (width - 1) / 2], [0, 1.1 * width * 0.78, (height - 1) / 2], [0, 0, 1]])
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n + 0.3
        eye = np.array([radius * np.sin(a), 1.3 + 0.2 * (i % 2), radius * np.cos(a)])
        R_wc = look_at(eye, np.array([0.0, 1.1, 0.0]))
        T_cw = rigid(R_wc.T, -R_wc.T @ eye)
        cams.append(StudioCamera(f"cam{i}", K, T_cw, width, height))
    return cams


def tag_views(folder: Path, cameras: list[StudioCamera], tags: list[tuple[int, np.ndarray]], frame: int,
              rng: np.random.Generator) -> None:
    """Render one multi-camera frame of Apriltags (id, T_world_tag) to ``folder/cam*/%05d.jpg``."""
    for cam in cameras:
        yy, xx = np.mgrid[0:cam.height, 0:cam.width]
        bg = (110 + 25 * np.sin(xx / 97.0) * np.cos(yy / 53.0) + rng.normal(0, 2, xx.shape)).astype(np.uint8)
        img = render_tags(bg, tags, cam.K, cam.T_cam_world, TAG_SIZE_M)
        write_image(folder / cam.name / f"{frame:05d}.jpg", img, jpeg_quality=95)
