"""Export of one sequence in the EMDB release format (``docs/formats.md``):
``ROOT/{subject}/{sequence}/`` with ``images/%05d.jpg`` (the phone's JPEG frames, unchanged),
``{subject}_{sequence}_data.pkl`` and ``{subject}_{sequence}_video.mp4`` (RGB beside the
reference body drawn over it). The folder is published atomically, staged in ``ROOT/.staging``
so that nothing but sequence folders ever appears under ``ROOT/{subject}/`` (TRAM reads every
entry there as a sequence), even after a crash."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from emdb_core.atomic import atomic_directory, atomic_write_bytes
from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import SmplSequence
from emdb_core.geometry.camera import project
from emdb_core.ingest.layout import sequence_key
from emdb_core.io.emdb_pickle import emdb_record, pickle_name, write_emdb_pickle
from emdb_core.io.record3d import R3DReader
from emdb_core.render.overlay import overlay_body, write_side_by_side_video

BATCH = 128
STAGING = ".staging"  # under the release root, beside the subject folders


def release_record(
    name: str,
    seq: SmplSequence,
    joints_world: np.ndarray,
    K: np.ndarray,
    T_cam_world: np.ndarray,
    size: tuple[int, int],
    good: np.ndarray,
    bboxes: np.ndarray,
    emdb1: bool,
    emdb2: bool,
) -> dict[str, Any]:
    """The release dict of a world-frame fit; ``kp2d`` are its joints (T, 24, 3) projected with the
    phone's camera; ``size`` is (width, height)."""
    if seq.frame != "world" or seq.betas.ndim != 1:
        raise ValueError(f"{name}: the release needs a world-frame fit with one betas (10,)")
    p_cam = np.einsum("tij,tkj->tki", T_cam_world[:, :3, :3], joints_world) + T_cam_world[:, None, :3, 3]
    return emdb_record(name, seq.gender, seq.poses_root, seq.poses_body, seq.trans, seq.betas, K, T_cam_world,
                       size[0], size[1], project(K, p_cam), good, bboxes, emdb1, emdb2)


def _frames(record: dict[str, Any], r3d: R3DReader, model: BodyModel) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    s, cam = record["smpl"], record["camera"]
    T = cam["extrinsics"]
    for start in range(0, record["n_frames"], BATCH):
        sl = slice(start, start + BATCH)
        verts = numpy_forward(model, s["poses_root"][sl], s["poses_body"][sl], s["trans"][sl], s["betas"])["vertices"]
        v_cam = np.einsum("tij,tvj->tvi", T[sl, :3, :3], verts) + T[sl, None, :3, 3]
        for k, i in enumerate(range(sl.start, min(sl.stop, record["n_frames"]))):
            rgb = r3d.rgb(i)
            yield rgb, overlay_body(rgb, v_cam[k], model.faces, cam["intrinsics"])


def export_sequence(root: Path, subject: str, sequence: str, record: dict[str, Any], r3d: R3DReader, model: BodyModel,
                    progress: Callable[[int, int], None] | None = None) -> Path:
    """Write the release folder of one sequence; returns it."""
    n = record["n_frames"]
    if r3d.n_frames != n:
        raise ValueError(f"{r3d.path}: {r3d.n_frames} frames, the record has {n}")
    name = sequence_key(subject, sequence)
    folder = root / subject / sequence
    with atomic_directory(folder, root / STAGING) as tmp:
        for i in range(n):
            atomic_write_bytes(tmp / "images" / f"{i:05d}.jpg", r3d.rgb_jpeg(i))
        write_emdb_pickle(tmp / pickle_name(name), record)

        def frames() -> Iterator[tuple[np.ndarray, np.ndarray]]:
            for k, pair in enumerate(_frames(record, r3d, model)):
                if progress is not None:
                    progress(k + 1, n)
                yield pair

        write_side_by_side_video(tmp / f"{name}_video.mp4", frames(), r3d.meta.fps)
    return folder
