"""The registered skeleton against the truth, the paper's recipe beside the default and the
functional bone lengths.

For each subject (men and women alternating, the simulator's shape draw, several seeds): the studio
scan and its keypoints, and the body calibration followed by the joint-centre movement
(``--movement`` s, EM alone); the functional bone lengths read from that EM log
(:mod:`emdb_core.calibration.joint_centres`) against the true body's; then the shape registration
by each recipe: the paper's (scan and keypoints; scan points inside the model and model vertices
outside the scan weigh 5 times more), the default (both sides weigh the same) and the default with
the bone lengths at each weight of ``--bone-weights``. The skeleton error is the mean and the
largest distance of the 24 T-pose joints of the registered β from the true β's, the pelvis at the
origin. Writes ``benchmarks/results/shape_registration.md``.

    .venv/bin/python benchmarks/shape_registration.py [--subjects 4] [--seeds 0,1,2]
        [--bone-weights 0.02,0.5] [--movement 13] [--profile paper] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
from support.results import REPO, write_results

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.calibration.joint_centres import bone_lengths
from emdb_core.calibration.shape import (
    PAPER_REGISTRATION,
    RegistrationConfig,
    register_shape,
    triangulate_keypoints,
)
from emdb_core.ingest import layout
from emdb_core.io.em_log import read_em_log
from emdb_core.io.openpose import frame_name, read_openpose_frame
from emdb_core.io.studio import read_mesh, read_studio_cameras
from emdb_core.synthetic.apriltag_recordings import studio_cameras, write_rig_recording
from emdb_core.synthetic.em_errors import EMHardware
from emdb_core.synthetic.profiles import PROFILES
from emdb_core.synthetic.simulate import SOURCE_V_OFFSET_M
from emdb_core.synthetic.studio_subject import write_calibration, write_scan
from emdb_core.synthetic.subject import make_subject


def rest_joints(model: BodyModel, betas: np.ndarray) -> np.ndarray:
    """T-pose joints (24, 3) [m] of ``betas``, the pelvis at the origin."""
    j = numpy_forward(model, np.zeros((1, 3)), np.zeros((1, 69)), np.zeros((1, 3)), betas)["joints"][0]
    return j - j[0]


def recipes(weights: list[float]) -> dict[str, RegistrationConfig]:
    """The compared registrations by label: the paper's, the default, the default with the bone
    lengths at each of ``weights``."""
    return {"paper (scan, keypoints, outside weighs 5)": dataclasses.replace(PAPER_REGISTRATION, bone_weight=0.0),
            "default (scan, keypoints)": dataclasses.replace(RegistrationConfig(), bone_weight=0.0),
            **{f"default + bone lengths, weight {w}": dataclasses.replace(RegistrationConfig(), bone_weight=w)
               for w in weights}}


def subject_row(seed: int, k: int, args: argparse.Namespace, weights: list[float]) -> tuple[list[str], list[float]]:
    """One subject's row of the table and its mean skeleton errors [mm] by recipe."""
    noise = PROFILES[args.profile]
    gender = ("male", "female")[k % 2]
    model = BodyModel(gender)
    subject = make_subject(f"P{k}", gender, np.random.default_rng([seed, k, 0]), model, noise, SOURCE_V_OFFSET_M)
    cams = studio_cameras(8, 1280, 720)
    hardware = EMHardware.draw(noise, np.random.default_rng([seed, 3]))
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        rig = write_rig_recording(work / "rig", work / "rig_truth", cams, 1.0, 5.0, noise, hardware,
                                  np.random.default_rng([seed, 1]))
        rng = np.random.default_rng([seed, k, 1])
        write_scan(work / "studio", subject, cams, noise, rng)
        write_calibration(work / "calibration", work / "calibration_truth.json", subject, cams, rig, 3.0, 10.0,
                          noise, hardware, rng, args.movement)
        em_path = work / "calibration" / layout.EM_LOG
        bones = bone_lengths(read_em_log(em_path), em_path)
        studio_cams = read_studio_cameras(work / "studio" / layout.CAMERAS_JSON)
        kp3d = triangulate_keypoints(studio_cams, [read_openpose_frame(
            work / "studio" / layout.SCAN_KEYPOINTS_DIR / c.name / frame_name(0))[0] for c in studio_cams])
        scan = read_mesh(work / "studio" / layout.SCAN_PLY)
    truth = rest_joints(model, subject.betas)
    bone_err = 1000 * np.abs(bones.length_m - bones.model_lengths(truth))
    cells = [str(seed), f"P{k}", gender, f"{np.abs(subject.betas).max():.2f}",
             f"{bone_err.mean():.1f} / {bone_err.max():.1f}", f"{1000 * bones.sigma_m.mean():.1f}"]
    errors = []
    for cfg in recipes(weights).values():
        t0 = time.perf_counter()
        fit = register_shape(model, np.asarray(scan.vertices), np.asarray(scan.vertex_normals), kp3d, cfg,
                             bones=bones)
        e = 1000 * np.linalg.norm(rest_joints(model, fit.betas) - truth, axis=1)
        errors.append(e.mean())
        cells.append(f"{e.mean():.1f} / {e.max():.1f} ({1000 * fit.model_to_scan_m:.1f}, "
                     f"{time.perf_counter() - t0:.0f} s)")
    return cells, errors


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=4, help="subjects per seed (men and women alternating)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--bone-weights", default="0.02,0.5", help="the registration's bone_weight values besides 0")
    ap.add_argument("--movement", type=float, default=13.0, help="the joint-centre movement's length [s]")
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "shape_registration.md")
    args = ap.parse_args()
    weights = [float(w) for w in args.bone_weights.split(",") if w]
    rows, errors = [], []
    for seed in (int(s) for s in args.seeds.split(",")):
        for k in range(args.subjects):
            cells, e = subject_row(seed, k, args, weights)
            rows.append(cells)
            errors.append(e)
            print(" | ".join(cells), flush=True)
    labels = list(recipes(weights))
    head = ["seed", "subject", "gender", "max abs beta", "bone length error mean / max [mm]", "bone sigma mean [mm]",
            *(f"skeleton error mean / max [mm] (model-to-scan mm, time): {r}" for r in labels)]
    table = "\n".join("| " + " | ".join(r) + " |" for r in [head, ["---"] * len(head), *rows])
    by_recipe = np.array(errors).T
    summary = "\n".join(f"- {r}: mean over subjects {e.mean():.1f} mm, worst subject {e.max():.1f} mm"
                        for r, e in zip(labels, by_recipe))
    write_results(args.out, f"### The registered skeleton, {len(rows)} subjects, profile `{args.profile}`\n\n"
                            f"Joint-centre movement {args.movement:g} s after the 3 s filmed calibration; "
                            f"8 studio cameras at 1280x720.\n\n{table}\n\n{summary}\n")
    print(summary)


if __name__ == "__main__":
    main()
