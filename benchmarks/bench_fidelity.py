"""How faithful is the capture bench? Paper Table 1 on simulated studio sequences, beside the paper.

Simulates studio (MVS) sequences, one subject per ``--subjects`` with ``--sequences`` studio
sequences each (the procedural studio activities; with ``--motion`` files or ``--recorded``
activities, the project's own example files, one sequence per recorded motion), runs the pipeline's
own assets in process (calibration, sync, stage 1, stage 2 and both ablations unless
``--no-ablations``, smoothing, the refinement and EMP, ``sequence_evaluation``, ``accuracy_report``)
in ``--stage1-mode`` and ``--stage2-mode`` (``paper`` or ``fast``), and prints Table 1's layout with
the paper's figures beside the bench's (both jitter conventions, the root trajectory error, the 2D
alignment and IoU), the ground truth's own jitter, the targets met, stage 2 smoothed ever harder
beside EMP, and the per-activity ground-truth jitter of every procedural activity.
The paper recipe of stage 2 costs about 3 s per frame and fit here, so its run is a short one
(a few hundred frames, ``--no-ablations``). Writes ``benchmarks/results/bench_fidelity.md``.

    .venv/bin/python benchmarks/bench_fidelity.py [--subjects 2] [--sequences 3] [--seconds 10]
        [--stage1-mode paper] [--stage2-mode fast] [--no-ablations] [--profile paper] [--set PARAM=VALUE ...]
        [--motion PATH ... | --recorded ACTIVITY ...] [--data DIR]
"""

from __future__ import annotations

import argparse
import functools
import shutil
import time
from pathlib import Path

import dagster as dg
import numpy as np
from support.results import write_results
from support.runs import recorded_capture

from emdb_assets.assets.calibration import em_source_offsets, skin_to_sensor_offsets, subject_shape
from emdb_assets.assets.evaluation import accuracy_report, sequence_evaluation
from emdb_assets.assets.fitting.refinement import FIT_NAMES, REFINEMENT_ASSETS
from emdb_assets.assets.fitting.stages import stage1_asset, stage2_asset, stage2_smoothed
from emdb_assets.assets.sync import synced_streams
from emdb_assets.io_managers import FOLDER_KEY, artefact_path, pipeline_resources
from emdb_assets.partitions import register
from emdb_assets.resources import BodyModelResource, CaptureRoots
from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import SmplSequence
from emdb_core.evaluation.against_reference import evaluate_fits
from emdb_core.evaluation.image_alignment import image_evidence
from emdb_core.evaluation.metrics import jitter
from emdb_core.evaluation.protocols import pooled
from emdb_core.evaluation.report import TABLE1_METRICS, TABLE1_PAPER, paper_table, table1_rows, with_ground_truth
from emdb_core.evaluation.results_table import from_table
from emdb_core.fitting.smoothing import smooth_fit
from emdb_core.io.artefacts import read_arrays
from emdb_core.io.release_reader import load_sequence
from emdb_core.synthetic.motion import ACTIVITIES, ProceduralMotion
from emdb_core.synthetic.profiles import PROFILES
from emdb_core.synthetic.simulate import STUDIO_ACTIVITIES, SimConfig, simulate
from emdb_core.synthetic.subject import body_track, make_subject

HERE = Path(__file__).resolve().parent
ABLATION_FITS = ("stage2_fit_no_rec", "stage2_fit_no_prior")
EVERYDAY = ("walk_loop", "arm_rotations", "leg_raises", "lunges", "crouches", "range_of_motion")


def activity_jitter(seconds: float = 12.0) -> dict[str, float]:
    """Ground-truth jitter [10 m/s³] of each procedural activity on one simulated subject."""
    model = BodyModel("male")
    subject = make_subject("P0", "male", np.random.default_rng(0), model, PROFILES["paper"], np.zeros(3))
    t = np.arange(0, seconds, 1 / 30)
    out = {}
    for name in ACTIVITIES:
        track = body_track(subject, ProceduralMotion(name, 1), t, np.zeros(2), 0.0)
        out[name] = jitter(
            numpy_forward(model, track.poses_root, track.poses_body, track.trans, subject.betas)["joints"]
        )
    return out


def stopped_by(result: dg.ExecuteInProcessResult) -> list[str]:
    """One line per blocking check that failed in ``result``: the asset, the check and its reason."""
    lines = []
    for e in result.get_asset_check_evaluations():
        if not e.passed and e.severity == dg.AssetCheckSeverity.ERROR:
            reason = e.metadata.get("reason")
            lines.append(f"{e.asset_key.to_user_string()} {e.check_name}: {reason.value if reason else 'failed'}")
    return lines


def run(data: Path, args: argparse.Namespace, stopped: list[str]) -> dict[str, dict[str, tuple[float, float]]]:
    """Table 1's figures of every fit on the bench; a sequence that a blocking check stops is
    evaluated on the fits it has, and ``stopped`` gets a line per failed check."""
    cfg = SimConfig(out=data / "raw", gt_out=data / "ground_truth", subjects=args.subjects, sequences=args.sequences,
                    studio_sequences=args.sequences, seconds=args.seconds, width=160, height=120, studio_cameras=4,
                    apriltag_seconds=6.0, calibration_fps=30.0, seed=args.seed, profile=args.profile,
                    motions=args.motion, overrides=dict(args.set))
    if not (data / "raw").is_dir():
        for done in simulate(cfg):
            print("simulated", done, flush=True)
    instance = dg.DagsterInstance.ephemeral()
    _, sequences = register(instance, cfg.out)
    resources = pipeline_resources(CaptureRoots(raw_root=str(cfg.out), output_root=str(data / "out"),
                                                ground_truth_root=str(cfg.gt_out)), BodyModelResource(torch_threads=2))
    variants = ["full", *([] if args.no_ablations else ["no_rec", "no_prior"])]
    stages = [stage1_asset(args.stage1_mode), *(stage2_asset(v, args.stage2_mode) for v in variants), stage2_smoothed]
    fits = [*stages, *REFINEMENT_ASSETS]
    assets = [em_source_offsets, subject_shape, skin_to_sensor_offsets, synced_streams, *fits,
              sequence_evaluation, accuracy_report]

    def todo(chosen: list[dg.AssetsDefinition], key: str | None) -> list[dg.AssetsDefinition]:
        """``chosen``, less (with --reuse) those whose artefact is on disk already."""
        def on_disk(a: dg.AssetsDefinition) -> bool:
            folder = a.metadata_by_key[a.key].get(FOLDER_KEY, "dataset")
            return artefact_path(data / "out", a.key.path[-1], key, "sequence" if key else "dataset", "npz",
                                 folder).is_file()
        return [a for a in chosen if not (args.reuse and on_disk(a))]

    if todo([em_source_offsets], None):
        assert dg.materialize(assets, selection=[em_source_offsets], resources=resources, instance=instance).success
    for key in sequences:
        t0 = time.time()
        chosen = todo([subject_shape, skin_to_sensor_offsets, synced_streams, *fits], key)
        result = dg.materialize(assets, selection=[*chosen, sequence_evaluation], partition_key=key,
                                 resources=resources, instance=instance, raise_on_error=False)
        if not result.success:
            stopped += [f"{key}: {line}" for line in stopped_by(result)] or [f"{key}: a step failed"]
            assert dg.materialize(assets, selection=[sequence_evaluation], partition_key=key, resources=resources,
                                  instance=instance).success
        print(f"{key}: {time.time() - t0:.0f} s", flush=True)
    result = dg.materialize(assets, selection=[accuracy_report], resources=resources, instance=instance)
    results = from_table(result.output_for_node("accuracy_report"))
    return table1_rows(results, FIT_NAMES)


def targets(ours: dict[str, dict[str, tuple[float, float]]]) -> list[tuple[str, bool]]:
    """The calibration targets against the paper's Table 1, for the fits the run has."""
    def mean(fit: str, metric: str) -> float:
        return ours[fit][metric][0]

    rows = []
    for fit, stage in (("stage1_fit", "stage 1"), ("stage2_fit", "stage 2")):
        if fit not in ours:
            continue
        mpjpe, jitter = TABLE1_PAPER[fit][0][0], TABLE1_PAPER[fit][2]
        rows += [(f"{stage} jitter (no transl.) within the paper's {jitter[0]} ± {jitter[1]}",
                  abs(mean(fit, "jitter_no_trans") - jitter[0]) <= jitter[1]),
                 (f"{stage} MPJPE-PA within ±30 % of {mpjpe} mm", abs(mean(fit, "mpjpe_pa_mm") - mpjpe) <= 0.3 * mpjpe)]
    if all(a in ours for a in (*ABLATION_FITS, "stage2_fit")):
        rows.append(("both ablations worse than stage 2 (MPJPE-PA)",
                     all(mean(a, "mpjpe_pa_mm") > mean("stage2_fit", "mpjpe_pa_mm") for a in ABLATION_FITS)))
    return rows


SMOOTHING_WINDOWS = (7, 15, 31, 61)  # Savitzky-Golay windows [frames] of ever harder smoothing
SMOOTHING_METRICS = [("jitter_no_trans", "jitter, no transl."), ("jitter_trans", "jitter, with transl."),
                     ("mpjpe_pa_mm", "MPJPE-PA [mm]"), ("align_px", "2D align. [px]"), ("iou_pct", "IoU [%]")]


def hard_smoothing(data: Path) -> str:
    """Stage 2 smoothed ever harder (Savitzky-Golay, order 2, the windows of :data:`SMOOTHING_WINDOWS`)
    beside EMP, pooled over the sequences that reached EMP: does smoothing alone reach EMP's jitter
    without losing the body and the image (the paper's supplementary)?"""
    pool: dict[str, dict[str, list]] = {}
    model_for = functools.cache(BodyModel)
    for truth in sorted((data / "ground_truth").glob("*/*/*_data.pkl")):
        subject, seq = truth.parent.parent.name, truth.parent.name
        folder = data / "out" / subject / seq
        if not (folder / "emp_fit.npz").is_file():
            continue
        s2 = SmplSequence.from_arrays(read_arrays(folder / "stage2_fit.npz"))
        fits = {"EMP": SmplSequence.from_arrays(read_arrays(folder / "emp_fit.npz")),
                **{f"stage 2, window {w}": smooth_fit(s2, w) for w in SMOOTHING_WINDOWS if w <= s2.n_frames}}
        ref = load_sequence(truth.parent)
        image = image_evidence(data / "raw" / subject / seq, ref)
        results = evaluate_fits(ref, fits, model_for, image.release.T_cam_world, image)
        for name in fits:
            for protocol in ("accuracy", "image"):
                pool.setdefault(name, {}).setdefault(protocol, []).extend(results[protocol, name])
    if not pool:
        return ""
    rows = {name: pooled(r["accuracy"]) | pooled(r["image"]) for name, r in pool.items()}
    header = "| fit | " + " | ".join(label for _, label in SMOOTHING_METRICS) + " |"
    return ("\n### Stage 2 smoothed harder, beside EMP (Savitzky-Golay, order 2; the same frames)\n\n" + header + "\n|"
            + "---|" * (len(SMOOTHING_METRICS) + 1) + "\n"
            + "".join(f"| {name} | " + " | ".join(f"{r[k][0]:.2f}" for k, _ in SMOOTHING_METRICS) + " |\n"
                      for name, r in rows.items()))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subjects", type=int, default=2)
    ap.add_argument("--sequences", type=int, default=3, help="studio sequences per subject")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--stage1-mode", default="paper", choices=["fast", "paper"])
    ap.add_argument("--stage2-mode", default="fast", choices=["fast", "paper"],
                    help="stage 2 and its ablations; paper costs about 2.9 s per frame and fit on this machine")
    ap.add_argument("--no-ablations", action="store_true",
                    help="fit stage 2 without its two ablations (a paper-recipe run of stage 2 costs a third)")
    ap.add_argument("--profile", default="paper", choices=sorted(PROFILES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", type=lambda s: (s.split("=")[0], float(s.split("=")[1])), action="append", default=[],
                    metavar="PARAM=VALUE")
    ap.add_argument("--motion", type=Path, nargs="+", default=[], help="recorded motion files (AMASS layout)")
    ap.add_argument("--recorded", nargs="*", default=[], metavar="ACTIVITY",
                    help="add the project's own example recorded-motion files of these activities (written "
                         "in the AMASS layout under the work folder)")
    ap.add_argument("--activity-seconds", type=float, default=12.0, help="length of each activity's jitter probe")
    ap.add_argument("--data", type=Path, default=Path("data/bench_fidelity"), help="work folder (replaced)")
    ap.add_argument("--reuse", action="store_true",
                    help="keep the work folder: its simulation, and the artefacts under its out/ not fitted again")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "bench_fidelity.md")
    args = ap.parse_args(argv)
    if not args.reuse:
        shutil.rmtree(args.data, ignore_errors=True)
    t0 = time.time()
    if args.recorded:  # the same files again on --reuse: they are written deterministically
        args.motion += recorded_capture(args.data, tuple(args.recorded), args.seconds, args.seed)
    stopped: list[str] = []
    ours = run(args.data, args, stopped)
    what = (f"{len(args.motion)} recorded motion(s) ({', '.join(p.stem for p in args.motion)}), one studio sequence "
            f"each" if args.motion else f"{args.subjects} subject(s) × {args.sequences} studio sequence(s), procedural "
            f"studio activities {STUDIO_ACTIVITIES[:args.sequences + args.subjects - 1]}")
    md = paper_table(f"Paper Table 1 on the bench: {what}, {args.seconds:g} s, profile {args.profile}, stage 1 "
                     f"{args.stage1_mode}, stage 2 {args.stage2_mode}", TABLE1_METRICS, with_ground_truth(ours),
                     TABLE1_PAPER)
    md += "\n| target | met |\n|---|---|\n" + "".join(f"| {t} | {'yes' if ok else 'no'} |\n" for t, ok in targets(ours))
    md += hard_smoothing(args.data)
    acts = activity_jitter(args.activity_seconds)
    md += (f"\n### Ground-truth jitter of the procedural activities [10 m/s³] ({args.activity_seconds:g} s each; "
           "everyday ≤ 5, impact ≤ 15)\n\n"
           "| activity | kind | jitter |\n|---|---|---|\n"
           + "".join(f"| {a} | {'everyday' if a in EVERYDAY else 'impact'} | {v:.2f} |\n" for a, v in acts.items()))
    overrides = ", ".join(f"{k}={v:g}" for k, v in args.set) or "none"
    md += "".join(f"\n- stopped: {line}" for line in stopped) + ("\n" if stopped else "")
    md += f"\nOverrides: {overrides}. Wall time {time.time() - t0:.0f} s on this machine.\n"
    print(md)
    write_results(args.out, md)


if __name__ == "__main__":
    main()
