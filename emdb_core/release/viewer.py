"""The browser viewer of a released sequence: one self-contained HTML file that opens from disk,
with no server and no network.

The page carries the body model's shaped rest pose for the sequence's β (template, joints,
faces, the 4 largest skinning weights of each vertex), the per-frame pose parameters, the phone's
cameras, the root path, downscaled RGB frames and per-frame plots, as base64 arrays in a JSON
payload, and the script (``web/viewer.min.js``: ``viewer/src/main.js`` bundled with three.js from
the npm registry by ``scripts/setup.sh``). The page skins the mesh itself (three.js's linear blend
skinning), without SMPL's pose-corrective blend shapes: :func:`skinning_error_mm` measures what
that leaves out, and the page says it.

Frames: the release's world (ARKit's, y up, metres) for bodies, paths and the floor; cameras as the
release's ``T_cam_world`` (OpenCV: x right, y down, z forward).

With the user's licensed SMPL files the page holds SMPL-derived geometry, for local use only, as
SMPL's licence requires; it says so. With the embedded procedural model it is free to share.
"""

from __future__ import annotations

import argparse
import base64
import functools
import hashlib
import html
import json
import os
import webbrowser
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from string import Template
from typing import Any

import cv2
import numpy as np

from emdb_core.atomic import atomic_write_bytes
from emdb_core.body.model import SMPL_DIR_ENV, BodyModel, numpy_forward
from emdb_core.evaluation.metrics import jitter_per_frame, mpjpe_pa_mm
from emdb_core.help_text import plain
from emdb_core.io.emdb_pickle import EMDB_FPS
from emdb_core.io.errors import InputFileError, one_line_errors
from emdb_core.io.images import encode_image, read_image
from emdb_core.io.release_reader import load_sequence

SCRIPT = Path(__file__).parent / "web" / "viewer.min.js"
PAGE = Path(__file__).parent / "web" / "page.html"  # the page's layout: a string.Template
VIEWER_SUFFIX = "_viewer.html"
INFLUENCES = 4  # skinning weights per vertex in three.js
IMAGE_PX = 240  # longest side of the embedded RGB frames: a side panel, a few kB each
IMAGE_QUALITY = 70
FLOOR_PERCENTILE = 5  # of the per-frame lowest vertex height: the floor, robust to the frames of a jump
BATCH = 256  # frames posed at a time
BACKGROUND = "#20232a"
FRUSTUM_DEPTH_M = 0.3  # how far the drawn frustum reaches in front of the phone
COLOURS = {"fit": "#d9a066", "truth": "#6fa8dc"}
FREE_TO_SHARE = ("Body model: the project's procedural model in SMPL's layout (MIT licence); this page is free "
                 "to share.")
SMPL_LOCAL_ONLY = ("Body model: your licensed SMPL files ({file}). This page holds SMPL-derived geometry: keep it "
                   "for your own non-commercial research use and do not share it (SMPL's licence).")

ModelFor = Callable[[str], BodyModel]


def _b64(a: np.ndarray, dtype: str) -> dict[str, str]:
    return {"dtype": dtype, "data": base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode()}


def _skeleton(model: BodyModel, betas: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What the page skins with for ``betas`` (10,): shaped rest vertices (V, 3) and joints (24, 3)
    [m], and each vertex's :data:`INFLUENCES` largest skinning weights, renormalised, with their
    joints (V, INFLUENCES)."""
    zeros = np.zeros((1, 3))
    rest = numpy_forward(model, zeros, np.zeros((1, 69)), zeros, betas)
    weights = model.smpl.lbs_weights.detach().cpu().numpy()
    index = np.argsort(-weights, axis=1)[:, :INFLUENCES]
    top = np.take_along_axis(weights, index, axis=1)
    return rest["vertices"][0], rest["joints"][0], index, top / top.sum(1, keepdims=True)


def rest_pose(model: BodyModel, betas: np.ndarray) -> dict[str, Any]:
    """The page's skinned model for ``betas`` (:func:`_skeleton`), with the faces and the
    kinematic tree's parents."""
    v_rest, joints, index, weights = _skeleton(model, betas)
    parents = model.smpl.parents.cpu().numpy().astype(int)
    return {"v_rest": _b64(v_rest, "f4"), "joints_rest": _b64(joints, "f4"),
            "faces": _b64(model.faces, "u2" if model.faces.max() < 2 ** 16 else "u4"),
            "skin_index": _b64(index, "u1"), "skin_weight": _b64(weights, "f4"),
            "parents": [int(p) if i else -1 for i, p in enumerate(parents)]}


def skinning_error_mm(model: BodyModel, smpl: dict[str, np.ndarray], frames: np.ndarray) -> tuple[float, float]:
    """Mean and largest vertex distance [mm] between the page's skinning (rest pose, 4 weights, no
    pose-corrective shapes) and the body model's own vertices, on ``frames`` of ``smpl``."""
    v_rest, J, index, top = _skeleton(model, smpl["betas"])
    weights = np.zeros((len(v_rest), len(J)))
    np.put_along_axis(weights, index, top, axis=1)
    posed = numpy_forward(model, smpl["poses_root"][frames], smpl["poses_body"][frames], smpl["trans"][frames],
                          smpl["betas"])
    errors = []
    for k in range(len(frames)):
        R = posed["rot_global"][k]  # (24, 3, 3): each joint's rotation in the world
        t = posed["joints"][k] - np.einsum("jab,jb->ja", R, J)  # each joint moves x to R (x - J) + its posed place
        v = np.einsum("vj,jab,vb->va", weights, R, v_rest) + weights @ t
        errors.append(np.linalg.norm(v - posed["vertices"][k], axis=1))
    e = 1000 * np.concatenate(errors)
    return float(e.mean()), float(e.max())


def _posed(model: BodyModel, smpl: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's joints (T, 24, 3) and lowest vertex height (T,) [m], posed :data:`BATCH` frames
    at a time."""
    joints, lowest = [], []
    for s in range(0, len(smpl["trans"]), BATCH):
        sl = slice(s, s + BATCH)
        out = numpy_forward(model, smpl["poses_root"][sl], smpl["poses_body"][sl], smpl["trans"][sl], smpl["betas"])
        joints.append(out["joints"])
        lowest.append(out["vertices"][..., 1].min(axis=1))
    return np.concatenate(joints), np.concatenate(lowest)


def _frames(images: Path, n: int) -> list[str]:
    """The sequence's RGB frames as base64 JPEGs of at most :data:`IMAGE_PX`."""
    out = []
    for i in range(n):
        rgb = read_image(images / f"{i:05d}.jpg")
        scale = IMAGE_PX / max(rgb.shape[:2])
        small = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else rgb
        out.append(base64.b64encode(encode_image(small, ".jpg", IMAGE_QUALITY)).decode())
    return out


def _per_frame(values: np.ndarray, n: int, first: int) -> np.ndarray:
    """``values`` placed from frame ``first`` on, NaN elsewhere (n,)."""
    out = np.full(n, np.nan)
    out[first:first + len(values)] = values
    return out


@dataclass(frozen=True)
class Viewer:
    """What the page of one sequence shows: its record, its truth (or none) and their models."""

    record: dict[str, Any]
    truth: dict[str, Any] | None
    model_for: ModelFor
    images: Path | None

    def payload(self) -> dict[str, Any]:
        """The page's JSON payload (see the module docstring)."""
        d, n = self.record, self.record["n_frames"]
        model = self.model_for(d["gender"])
        bodies, models = [], []
        shown = [("fit", "the release", d, "f")]
        if self.truth:
            shown.append(("truth", "ground truth", self.truth, "g"))
        joints, lowest = {}, {}
        for kind, label, rec, key in shown:
            m = self.model_for(rec["gender"])
            s = rec["smpl"]
            models.append(rest_pose(m, s["betas"]))
            poses = np.concatenate([s["poses_root"], s["poses_body"]], axis=1)
            bodies.append({"label": label, "key": key, "colour": COLOURS[kind], "model": len(models) - 1,
                           "poses": _b64(poses, "f4"), "trans": _b64(s["trans"], "f4")})
            joints[kind], lowest[kind] = _posed(m, s)
        pelvis = joints["fit"][:, 0]
        good = d["good_frames_mask"]
        # the jitter of the frames i-2 .. i+1 at frame i
        jitter = jitter_per_frame(joints["fit"] - joints["fit"][:, :1], EMDB_FPS)
        plots = [{"label": "jitter without the translation", "unit": "10 m/s³", "colour": "#e06666",
                  "values": _b64(_per_frame(jitter, n, 2), "f4")}]
        if self.truth:
            plots.append({"label": "MPJPE-PA against the ground truth", "unit": "mm", "colour": "#93c47d",
                          "values": _b64(mpjpe_pa_mm(joints["fit"], joints["truth"]), "f4")})
        cam = d["camera"]
        centre = np.median(pelvis[:, [0, 2]], axis=0)
        extent = np.ptp(pelvis[:, [0, 2]], axis=0).max() if n > 1 else 0.0
        licence = (SMPL_LOCAL_ONLY.format(file=model.path.name) if model.source == "smpl" else FREE_TO_SHARE)
        return {"name": d["name"], "n_frames": n, "fps": EMDB_FPS, "good": _b64(good, "u1"),
                "background": BACKGROUND, "models": models, "bodies": bodies, "root_path": _b64(pelvis, "f4"),
                "floor": {"y": float(np.percentile(lowest["fit"], FLOOR_PERCENTILE)), "centre": centre.tolist(),
                          "size": int(np.ceil(extent + 4))},
                "camera": {"K": np.asarray(cam["intrinsics"], float).ravel().tolist(), "width": cam["width"],
                           "height": cam["height"], "T_cam_world": _b64(cam["extrinsics"], "f4"),
                           "frustum_depth_m": FRUSTUM_DEPTH_M},
                "images": _frames(self.images, n) if self.images else None, "plots": plots, "licence": licence}


HINT = ("Drag to orbit, right-drag to pan, wheel to zoom; ←/→ step a frame; the keys in brackets switch what is "
        "shown. Shaded in the plots: frames outside the good-frames mask.")


def viewer_html(viewer: Viewer, skinning_mm: tuple[float, float]) -> str:
    """The page of ``viewer``; ``skinning_mm`` the page's skinning error against the body model."""
    if not SCRIPT.is_file():
        raise FileNotFoundError(f"{SCRIPT}: the viewer's script is not built; run `bash scripts/setup.sh` (needs npm)")
    data = viewer.payload()
    note = (f"{data['licence']} The mesh is skinned in the page without SMPL's pose-corrective shapes: "
            f"{skinning_mm[0]:.1f} mm from the model's vertices on average, {skinning_mm[1]:.0f} mm at most.")
    script = SCRIPT.read_text()
    if any(marker in script.lower() for marker in ("</script", "<!--", "<script")):
        raise ValueError(f"{SCRIPT}: the bundle holds an HTML script marker; it cannot be inlined unchanged")
    digest = base64.b64encode(hashlib.sha256(script.encode()).digest()).decode()
    return Template(PAGE.read_text()).substitute(
        title=html.escape(data["name"]), background=BACKGROUND, hint=html.escape(HINT), note=html.escape(note),
        payload=inline_json(data), script=script, script_hash=f"'sha256-{digest}'")


def inline_json(data: Any) -> str:
    """``data`` as JSON to inline in an HTML script element: ``<``, ``>`` and ``&`` as JSON's
    unicode escapes, so no string in it (a sequence name holding ``<!--`` or ``</script>``) can
    end the element or change how the browser reads it."""
    text = json.dumps(data, separators=(",", ":"))
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def viewer_path(folder: Path) -> Path:
    """Where a release sequence folder's page goes: beside its pickle."""
    return folder / f"{folder.parent.name}_{folder.name}{VIEWER_SUFFIX}"


def write_viewer(folder: Path, model_for: ModelFor, truth_folder: Path | None = None, out: Path | None = None) -> Path:
    """Write the page of the release sequence ``folder`` (its pickle and ``images/``), with the
    studio truth of ``truth_folder`` (same layout) if given, to ``out`` (default
    :func:`viewer_path`), atomically; the path. A missing or bad pickle raises
    :class:`InputFileError` naming the file and the field."""
    model_for = functools.cache(model_for)  # a model per gender, loaded once
    record = load_sequence(folder)
    truth = load_sequence(truth_folder) if truth_folder is not None else None
    if truth is not None and truth["n_frames"] != record["n_frames"]:
        raise InputFileError(truth_folder, f"n_frames: {truth['n_frames']}, the release has {record['n_frames']}")
    images = folder / "images"
    viewer = Viewer(record, truth, model_for, images if images.is_dir() else None)
    frames = np.linspace(0, record["n_frames"] - 1, min(record["n_frames"], 8)).round().astype(int)
    page = viewer_html(viewer, skinning_error_mm(model_for(record["gender"]), record["smpl"], frames))
    path = out or viewer_path(folder)
    atomic_write_bytes(path, page.encode())
    return path


def main(argv: list[str] | None = None) -> None:
    """emdb-view: write the browser viewer of one release sequence folder (ours or the public EMDB
    release's: ``{subject}_{sequence}_data.pkl`` and ``images/``) beside its pickle, or to
    ``--out``; ``--open`` opens it in the default browser. The body model is the embedded one, or
    the SMPL files of ``--smpl-dir`` (default ``EMDB_SMPL_DIR``)."""
    ap = argparse.ArgumentParser(description=plain(main.__doc__),
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("folder", type=Path, help="release sequence folder, e.g. RELEASE/P0/09_outdoor_walk")
    ap.add_argument("--gt", type=Path, default=None, help="ground-truth sequence folder in the same layout, shown "
                                                          "in a second colour with MPJPE-PA per frame")
    ap.add_argument("--smpl-dir", default=os.environ.get(SMPL_DIR_ENV) or None, help="folder of SMPL model files")
    ap.add_argument("--out", type=Path, default=None, help="HTML file to write (default: beside the pickle)")
    ap.add_argument("--open", action="store_true", help="open the page in the default browser")
    a = ap.parse_args(argv)
    if a.out is not None and (a.out.is_dir() or not a.out.parent.is_dir()):
        why = "is a folder" if a.out.is_dir() else "its folder does not exist"
        ap.exit(2, f"emdb-view: error: --out {a.out}: {why}; name the HTML file to write\n")
    with one_line_errors("emdb-view", FileNotFoundError):
        path = write_viewer(a.folder, lambda gender: BodyModel(gender, a.smpl_dir), a.gt, a.out)
    print(path)
    if a.open:
        webbrowser.open(path.resolve().as_uri())


if __name__ == "__main__":
    main()
