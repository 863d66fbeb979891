"""Recorded motion as the simulator's input: AMASS files and EMDB release pickles.

Layouts read (the first that fits; anything else is an unknown layout):

- **AMASS** ``.npz``: ``poses`` (T, 156) SMPL-H or (T, 72) SMPL axis-angle, ``trans`` (T, 3) [m],
  ``betas`` (≥ 10,), ``mocap_framerate`` [Hz], ``gender``; z up (AMASS's world), turned to y up when
  placed.
- **EMDB release** ``.pkl``: ``smpl`` with ``poses_root`` (T, 3), ``poses_body`` (T, 69), ``trans``
  (T, 3), ``betas`` (≥ 10,) or (T, ≥ 10); ``gender``; 30 fps, y up (read with the restricted unpickler).

SMPL-H's 52 joints map to SMPL's 24: the root and joints 1-21 are the same joints in both; SMPL's
hand joints 22/23 take SMPL-H's ``left_middle1``/``right_middle1`` rotation (the wrist child
nearest to SMPL's hand joint). The first 10 betas are the subject's shape (of the gender's model).

:meth:`RecordedMotion.placed` puts the motion on the scene: its first frame faces the phone (+z) at
the start position, the feet's 5th-percentile lowest height on the floor. :meth:`frames` resamples
it at any times (SLERP per joint, linear translation), starting at the preamble's blend
(:data:`~emdb_core.synthetic.motion.BLEND_START_S`) and holding its last frame after its end.
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import rest_pelvis
from emdb_core.geometry.camera import reroot
from emdb_core.geometry.rotations import aa_to_matrix
from emdb_core.io.artefacts import load_npz
from emdb_core.io.emdb_pickle import EMDB_FPS, read_emdb_pickle
from emdb_core.io.errors import InputFileError, checked_array
from emdb_core.synthetic.motion import (
    ACTIVITIES,
    BLEND_S,
    BLEND_START_S,
    MotionFrames,
    ProceduralMotion,
    fade_in,
    foot_height,
    slerp_aa,
)
from emdb_core.synthetic.profiles import PROFILES
from emdb_core.synthetic.subject import body_track, make_subject

GENDERS = ("male", "female", "neutral")
MIN_SECONDS = 1.0
# No person moves faster: the fastest measured sprint peaks at 12.3 m/s (Bolt's 100 m world record,
# Berlin 2009, laser speed measurement in the IAAF's biomechanical report); a fall from a 6 m jump
# would reach 11 m/s. A root faster than this between two frames is a broken file, not a motion.
MAX_ROOT_SPEED_M_S = 12.5
SMPLH_MIDDLE1 = 3  # index of left_middle1 / right_middle1 within each SMPL-H hand's 15 joints
R_YUP_FROM_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
SUFFIXES = (".npz", ".pkl")


@dataclass(frozen=True)
class RecordedMotion:
    """``poses`` (T, 24, 3) axis-angle (root first), ``trans`` (T, 3) [m] in the file's world (z up
    where ``z_up``), ``betas`` (10,), ``gender``, ``fps`` [Hz], ``name`` (sanitised file stem)."""

    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    gender: str
    fps: float
    name: str
    z_up: bool = False

    @property
    def seconds(self) -> float:
        return (len(self.poses) - 1) / self.fps

    def placed(self, model: BodyModel) -> RecordedMotion:
        """The motion in y-up world coordinates, turned about the vertical so its first frame faces +z,
        moved so its first root position is at x = z = 0, with the feet's 5th-percentile lowest
        height at y = 0 (``model`` gives the rest pelvis the root turns about)."""
        R_up = Rotation.from_matrix(R_YUP_FROM_ZUP if self.z_up else np.eye(3))
        fwd = (R_up * Rotation.from_rotvec(self.poses[0, 0])).apply([0.0, 0.0, 1.0])
        R_world = (Rotation.from_rotvec([0.0, -np.arctan2(fwd[0], fwd[2]), 0.0]) * R_up).as_matrix()
        poses = self.poses.copy()
        poses[:, 0], trans = reroot(np.broadcast_to(R_world, (len(poses), 3, 3)), np.zeros(3),
                                    aa_to_matrix(self.poses[:, 0]), self.trans, rest_pelvis(model, self.betas))
        trans[:, [0, 2]] -= trans[0, [0, 2]]
        out = numpy_forward(model, poses[:, 0], poses[:, 1:].reshape(-1, 69), trans, self.betas)
        trans[:, 1] -= np.percentile(foot_height(out["joints"], out["vertices"]), 5)
        return replace(self, poses=poses, trans=trans, z_up=False)

    def frames(self, t: np.ndarray) -> MotionFrames:
        """The motion at times ``t`` [s] of a sequence (frame 0 at the blend's start), the preamble
        blended in."""
        t = np.asarray(t, float)
        f = np.clip((t - BLEND_START_S) * self.fps, 0.0, len(self.poses) - 1.0)
        i0 = np.minimum(np.floor(f).astype(int), len(self.poses) - 2)
        a = f - i0
        poses = slerp_aa(self.poses[i0], self.poses[i0 + 1], a)
        trans = (1 - a)[:, None] * self.trans[i0] + a[:, None] * self.trans[i0 + 1]
        blended, w = fade_in(t, poses)
        n = len(t)
        return MotionFrames(blended[:, 0], blended[:, 1:].reshape(n, 69), np.zeros((n, 2)), np.zeros(n), np.zeros(n),
                            trans, w)


def sanitise_name(stem: str) -> str:
    """A file stem as a sequence-name part: lower case, runs of other characters as one ``_``."""
    name = re.sub(r"[^a-z0-9]+", "_", stem.lower()).strip("_")[:48].strip("_")
    return name or "motion"


def motion_files(paths: list[Path]) -> list[Path]:
    """The motion files named, folders searched recursively for ``.npz``/``.pkl``, sorted per folder."""
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(q for q in p.rglob("*") if q.suffix in SUFFIXES and q.is_file())
            if not found:
                raise InputFileError(p, "no .npz or .pkl motion files in this folder")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise InputFileError(p, "motion file not found")
    return out


def _gender(path: Path, value: object) -> str:
    g = value.item() if isinstance(value, np.ndarray) and value.ndim == 0 else value
    g = g.decode() if isinstance(g, bytes) else g
    if not isinstance(g, str) or g.strip().lower() not in GENDERS:
        raise InputFileError(path, f"unknown gender {g!r}; expected one of {GENDERS}", field="gender")
    return g.strip().lower()


def _betas(path: Path, data: dict) -> np.ndarray:
    """The first 10 betas of ``data["betas"]`` (N,) or (T, N) (the first frame's), N ≥ 10."""
    if "betas" not in data:
        raise InputFileError(path, "missing", field="betas")
    b = np.asarray(data["betas"], dtype=np.float64)
    b = b[0] if b.ndim == 2 else b
    if b.ndim != 1 or len(b) < 10:
        raise InputFileError(path, f"shape {np.shape(data['betas'])}, expected at least 10 betas", field="betas")
    if not np.isfinite(b).all():
        raise InputFileError(path, "contains NaN or inf", field="betas")
    return b[:10]


def _from_amass(path: Path, data: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, float]:
    poses = checked_array(path, data, "poses", (None, None))
    if poses.shape[1] == 156:
        hands = poses[:, 66:].reshape(-1, 2, 15, 3)[:, :, SMPLH_MIDDLE1]
        poses = np.concatenate([poses[:, :66].reshape(-1, 22, 3), hands], axis=1)
    elif poses.shape[1] == 72:
        poses = poses.reshape(-1, 24, 3)
    else:
        raise InputFileError(path, f"shape {poses.shape}, expected (T, 156) SMPL-H or (T, 72) SMPL", field="poses")
    trans = checked_array(path, data, "trans", (len(poses), 3))
    fps = checked_array(path, data, "mocap_framerate", ())
    if not 1.0 <= float(fps) <= 1000.0:
        raise InputFileError(path, f"{float(fps)} Hz is out of range (1-1000)", field="mocap_framerate")
    if "gender" not in data:
        raise InputFileError(path, "missing", field="gender")
    return poses, trans, _betas(path, data), _gender(path, data["gender"]), float(fps)


def _from_emdb(path: Path, data: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, float]:
    smpl = data["smpl"]
    if not isinstance(smpl, dict):
        raise InputFileError(path, "expected a dict", field="smpl")
    root = checked_array(path, smpl, "poses_root", (None, 3))
    body = checked_array(path, smpl, "poses_body", (len(root), 69))
    trans = checked_array(path, smpl, "trans", (len(root), 3))
    if "gender" not in data:
        raise InputFileError(path, "missing", field="gender")
    poses = np.concatenate([root[:, None], body.reshape(-1, 23, 3)], axis=1)
    return poses, trans, _betas(path, smpl), _gender(path, data["gender"]), EMDB_FPS


def read_motion(path: str | Path) -> RecordedMotion:
    """One motion file in either layout, checked: raises :class:`InputFileError` naming the file and
    the field for an unknown layout, NaN/inf, wrong shapes, under :data:`MIN_SECONDS`, an unknown
    gender, a root faster than :data:`MAX_ROOT_SPEED_M_S` between two frames."""
    path = Path(path)
    if path.suffix == ".npz":
        data = load_npz(path)
    elif path.suffix == ".pkl":
        data = read_emdb_pickle(path)
    else:
        raise InputFileError(path, "unknown motion file type; expected .npz (AMASS) or .pkl (EMDB)")
    if "poses" in data and "trans" in data:
        poses, trans, betas, gender, fps = _from_amass(path, data)
        z_up = True
    elif "smpl" in data:
        poses, trans, betas, gender, fps = _from_emdb(path, data)
        z_up = False
    else:
        raise InputFileError(path, f"unknown layout (keys {sorted(data)[:12]}); expected AMASS (poses, trans, "
                                   "betas, mocap_framerate, gender) or an EMDB pickle (smpl, gender)")
    seconds = (len(poses) - 1) / fps
    if seconds < MIN_SECONDS:
        raise InputFileError(path, f"motion of {seconds:.2f} s is shorter than {MIN_SECONDS:.0f} s", field="poses")
    speed = np.linalg.norm(np.diff(trans, axis=0), axis=1) * fps
    if speed.max() > MAX_ROOT_SPEED_M_S:
        k = int(speed.argmax())
        raise InputFileError(path, f"the root moves {speed[k]:.1f} m/s between frames {k} and {k + 1}, faster than "
                                   f"any person ({MAX_ROOT_SPEED_M_S} m/s)", field="trans")
    return RecordedMotion(poses, trans, betas, gender, fps, sanitise_name(path.stem), z_up)


def write_example_amass(path: Path, activity: str, seconds: float, gender: str = "female",
                        betas: np.ndarray | None = None, fps: float = 120.0, seed: int = 0) -> Path:
    """Write a procedural ``activity`` (its fully faded-in part) as an AMASS-layout file of our own:
    SMPL-H ``poses`` (T, 156) (hands zero but for SMPL's hand joints in ``*_middle1``), z-up ``trans``,
    16 ``betas``, ``mocap_framerate`` and ``gender``. For demos and tests; AMASS itself may not ship."""
    model = BodyModel(gender)
    b = np.zeros(10) if betas is None else np.asarray(betas, float)[:10]
    subject = make_subject("example", gender, np.random.default_rng(seed), model, PROFILES["clean"], np.zeros(3), b)
    t = BLEND_START_S + BLEND_S + np.arange(int(round(seconds * fps)) + 1) / fps
    track = body_track(subject, ProceduralMotion(activity, seed), t, np.zeros(2), 0.0)
    root, trans = reroot(np.broadcast_to(R_YUP_FROM_ZUP.T, (len(t), 3, 3)), np.zeros(3), aa_to_matrix(track.poses_root),
                         track.trans, rest_pelvis(model, b))
    hands = np.zeros((len(t), 2, 15, 3))
    body = track.poses_body.reshape(-1, 23, 3)
    hands[:, 0, SMPLH_MIDDLE1], hands[:, 1, SMPLH_MIDDLE1] = body[:, 21], body[:, 22]
    poses = np.concatenate([root, body[:, :21].reshape(-1, 63), hands.reshape(-1, 90)], axis=1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, poses=poses, trans=trans, betas=np.r_[b, np.zeros(6)], mocap_framerate=np.float64(fps),
             gender=np.str_(gender))
    return path


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Write an example recorded-motion file in the AMASS layout, made from a "
                                             "procedural activity (for trying `emdb-simulate --motion`).")
    ap.add_argument("out", type=Path, help="the .npz to write")
    ap.add_argument("--activity", default="walk_loop", choices=sorted(ACTIVITIES))
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--gender", default="female", choices=["male", "female"])
    ap.add_argument("--fps", type=float, default=120.0)
    a = ap.parse_args(argv)
    print(write_example_amass(a.out, a.activity, a.seconds, a.gender, fps=a.fps))


if __name__ == "__main__":
    main()
