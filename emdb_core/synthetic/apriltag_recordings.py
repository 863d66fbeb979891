"""Studio recordings of Apriltags seen by the calibrated studio cameras (studio frame: y up,
ground y = 0, OpenCV cameras):

- the rig recording: the EM source and 5 sensors, each with a tag, moved by hand for 15 s, giving
  the source offset O_0 and the tag offsets O_s of the supplementary's EM/MVS alignment;
- the phone recording: the phone carrying a tag, with its ARKit poses, for the phone-pose accuracy.

Offsets follow the supplementary's sigma(q, U, t, R) = (U R t + q, U R): the source origin is
sigma(tag_0, O_0) and each tag is sigma(sensor_s, O_s).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from emdb_core.atomic import atomic_write_json
from emdb_core.geometry.camera import cv_to_gl_pose, invert_rigid, rigid
from emdb_core.geometry.rotations import aa_to_matrix, look_at, matrix_to_quat_wxyz, random_rotation
from emdb_core.ingest import layout
from emdb_core.io.em_log import write_em_log
from emdb_core.io.images import write_image
from emdb_core.io.studio import StudioCamera, write_studio_cameras
from emdb_core.render.apriltags import render_tags
from emdb_core.synthetic.em_errors import EMHardware
from emdb_core.synthetic.em_stream import em_log_from_world
from emdb_core.synthetic.phone import arkit_estimate
from emdb_core.synthetic.profiles import NoiseProfile

TAG_SIZE_M = 0.08
SOURCE_TAG_ID = 0
PHONE_TAG_ID = 10
RIG_EM_TIME_OF_FRAME0_S = 100.0


def sigma_offset(R_o: np.ndarray, t_o: np.ndarray) -> np.ndarray:
    """The rigid transform (..., 4, 4) applied by sigma(., ., t_o, R_o) on the right of a pose."""
    return rigid(R_o, np.einsum("...ij,...j->...i", R_o, t_o))


def studio_cameras(n: int, width: int, height: int, radius: float = 1.5) -> list[StudioCamera]:
    """``n`` cameras on a circle of ``radius`` around the studio origin, looking at (0, 1.1, 0)."""
    f = 0.86 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n + 0.3
        eye = np.array([radius * np.sin(a), 1.3 + 0.2 * (i % 2), radius * np.cos(a)])
        R_world_cam = look_at(eye, np.array([0.0, 1.1, 0.0]))
        cams.append(StudioCamera(f"cam{i}", K, invert_rigid(rigid(R_world_cam, eye)), width, height))
    return cams


class TagImageWriter:
    """Writes multi-camera frames of tags to ``folder/cam*/%05d.jpg`` over a fixed textured
    background per camera plus sensor noise."""

    def __init__(self, folder: Path, cameras: list[StudioCamera], rng: np.random.Generator) -> None:
        self.folder, self.cameras, self.rng = folder, cameras, rng
        self.backgrounds = {}
        for cam in cameras:
            yy, xx = np.mgrid[0:cam.height, 0:cam.width]
            bg = 110 + 25 * np.sin(xx / 97.0 + len(self.backgrounds)) * np.cos(yy / 53.0)
            self.backgrounds[cam.name] = bg.astype(np.uint8)

    def write(self, frame: int, tags: list[tuple[int, np.ndarray]]) -> None:
        """Render tags (id, T_world_tag (4, 4)) into every camera for ``frame``."""
        for cam in self.cameras:
            bg = self.backgrounds[cam.name]
            img = bg + self.rng.integers(0, 6, bg.shape, dtype=np.uint8)  # sensor noise, sigma ~1.7
            write_image(self.folder / cam.name / f"{frame:05d}.jpg",
                        render_tags(img, tags, cam.K, cam.T_cam_world, TAG_SIZE_M), jpeg_quality=95)


def hand_motion(t: np.ndarray, centre: np.ndarray, rng: np.random.Generator, spin_s: float) -> np.ndarray:
    """Smooth hand-held motion (T, 4, 4) near ``centre``: wobbling position, one slow turn about the
    vertical every ``spin_s`` seconds, so every camera sees the tag's face (its -z axis) at times,
    and tilts of up to 40 deg about the two horizontal axes, so that rotations about every axis
    constrain the offsets."""
    w, ph = rng.uniform(0.2, 0.6, 3), rng.uniform(0, 2 * np.pi, 3)
    pos = centre + 0.12 * np.sin(np.outer(t, w) + ph)
    yaw = rng.uniform(0, 2 * np.pi) + 2 * np.pi * t / spin_s * rng.choice([-1, 1])
    aa = np.stack([0.7 * np.sin(0.9 * t + ph[0]), yaw, 0.6 * np.sin(1.3 * t + ph[1])], axis=1)
    return rigid(aa_to_matrix(aa) @ np.diag([1.0, -1.0, -1.0]), pos)


@dataclass
class RigTruth:
    """True offsets: source (index 0) and 5 sensors, ``R_o`` (6, 3, 3), ``t_o`` (6, 3) [m]."""

    R_o: np.ndarray
    t_o: np.ndarray

    @property
    def M_source(self) -> np.ndarray:
        return sigma_offset(self.R_o[0], self.t_o[0])


def write_rig_recording(root: Path, gt_root: Path, cams: list[StudioCamera], seconds: float, fps: float,
                        noise: NoiseProfile, hardware: EMHardware, rng: np.random.Generator) -> RigTruth:
    """Source + 5 tagged sensors moved by hand; EM and studio share frame times (LTC timecode)."""
    n, n_obj = int(round(seconds * fps)), 6
    t = np.arange(n) / fps
    truth = RigTruth(random_rotation(rng, np.radians(20), n_obj), rng.normal(0, 0.02, (n_obj, 3)))
    centres = np.array([0.0, 1.1, 0.0]) + rng.normal(0, 0.15, (n_obj, 3)) * [1, 0.4, 1]
    T_tag = np.stack([hand_motion(t, centres[o], rng, seconds) for o in range(n_obj)], axis=1)
    T_source = T_tag[:, 0] @ truth.M_source
    T_sensor = T_tag[:, 1:] @ invert_rigid(sigma_offset(truth.R_o[1:], truth.t_o[1:]))[None]
    T_all = np.concatenate([T_sensor, T_source[:, None]], axis=1)
    log = em_log_from_world(T_all[..., :3, 3], T_all[..., :3, :3], t + RIG_EM_TIME_OF_FRAME0_S,
                            [f"tagged_{i}" for i in range(1, n_obj)], noise.override(em_loss_enter=0.0), hardware, rng)
    write_em_log(root / layout.EM_LOG, log)
    write_studio_cameras(root / layout.CAMERAS_JSON, cams)
    images = TagImageWriter(root / layout.IMAGES_DIR, cams, rng)
    for i in range(n):
        images.write(i, [(o, T_tag[i, o]) for o in range(n_obj)])
    atomic_write_json(root / layout.META_JSON, {
        "fps": fps, "n_frames": n, "tag_size_m": TAG_SIZE_M,
        "tag_ids": {"source": SOURCE_TAG_ID, **{f"tagged_{o}": o for o in range(1, n_obj)}},
        "em_time_of_frame0_s": RIG_EM_TIME_OF_FRAME0_S, "sync": "LTC timecode: EM samples at the frame times"})
    atomic_write_json(gt_root / "truth.json", {
        "R_tag_to_source": truth.R_o[0].tolist(), "t_tag_to_source": truth.t_o[0].tolist(),
        "R_sensor_to_tag": truth.R_o[1:].tolist(), "t_sensor_to_tag": truth.t_o[1:].tolist(),
        "T_world_tag": T_tag.reshape(n, n_obj * 16).tolist()})
    return truth


def write_phone_tag_recording(root: Path, gt_path: Path, cams: list[StudioCamera], seconds: float, fps: float,
                              noise: NoiseProfile, rng: np.random.Generator) -> None:
    """The phone, carrying a tag, moved in the studio; ARKit poses in ARKit's own world frame."""
    n = int(round(seconds * fps))
    t = np.arange(n) / fps
    T_studio_tag = hand_motion(t, np.array([0.0, 1.2, 0.0]), rng, seconds)
    R_o, t_o = random_rotation(rng, np.radians(10)), np.array([0.0, 0.06, 0.0]) + rng.normal(0, 0.005, 3)
    T_studio_phone = T_studio_tag @ invert_rigid(sigma_offset(R_o, t_o))  # tag = sigma(phone, t_o, R_o)
    yaw = rng.uniform(0, 2 * np.pi)
    T_arkit_studio = rigid(aa_to_matrix(np.array([0.0, yaw, 0.0])), rng.normal(0, 1.0, 3) * [1, 0.2, 1])
    T_arkit_phone = arkit_estimate(T_arkit_studio[None] @ T_studio_phone, fps, noise, rng)
    poses_gl = cv_to_gl_pose(T_arkit_phone)
    q = matrix_to_quat_wxyz(poses_gl[:, :3, :3])
    images = TagImageWriter(root / layout.IMAGES_DIR, cams, rng)
    for i in range(n):
        images.write(i, [(PHONE_TAG_ID, T_studio_tag[i])])
    atomic_write_json(root / layout.ARKIT_POSES_JSON, {
        "convention": "Record3D: [qx, qy, qz, qw, tx, ty, tz] camera-to-world, ARKit frame (y up, -z forward)",
        "frame_times_s": t.tolist(),
        "poses": np.concatenate([q[:, 1:], q[:, :1], poses_gl[:, :3, 3]], axis=1).tolist()})
    atomic_write_json(root / layout.META_JSON, {"fps": fps, "n_frames": n, "tag_size_m": TAG_SIZE_M,
                                           "phone_tag_id": PHONE_TAG_ID, "sync": "LTC timecode"})
    atomic_write_json(
        gt_path,
        {
            "T_arkit_studio": T_arkit_studio.tolist(),
            "R_phone_to_tag": R_o.tolist(),
            "t_phone_to_tag": t_o.tolist(),
            "T_studio_phone_cv": T_studio_phone.reshape(n, 16).tolist(),
        },
    )
