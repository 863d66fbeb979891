"""Evaluation assets: each sequence's fits against the studio ground truth (all three protocols),
the accuracy report (paper Table 1), the baseline table on EMDB1 (Table 3), the global table on
EMDB2 and each subject's phone-pose accuracy. Results are long Parquet tables
(:mod:`emdb_core.evaluation.results_table`) stored by the table IO manager; the reports are also
Markdown files under ``outputs/reports`` and in the materialisation metadata."""

from functools import partial
from typing import Literal

import dagster as dg
import numpy as np
import pandas as pd
import pyarrow as pa

from emdb_assets.assets.fitting.refinement import EVALUATED_FITS, FIT_NAMES
from emdb_assets.assets.raw import (
    body_model_files,
    method_predictions,
    predictions_version,
    raw_ground_truth,
    raw_phone_tag,
)
from emdb_assets.assets.release import RELEASED_FIT, left_out_table, split_members
from emdb_assets.automation import FOLLOWS_INPUTS
from emdb_assets.data_versions import input_aware_version
from emdb_assets.io_managers import FOLDER_KEY
from emdb_assets.metadata import Pictures, table
from emdb_assets.partitions import sequence_partitions, subject_partitions
from emdb_assets.paths import fit_exists, fit_sequence, location, sequence_paths
from emdb_assets.resources import BodyModelResource, CaptureRoots
from emdb_core.atomic import atomic_write_bytes
from emdb_core.body.sequence import SmplSequence, pose, world_to_camera
from emdb_core.calibration.rig import read_recording_meta
from emdb_core.calibration.tag_tracking import track_tags
from emdb_core.evaluation.against_reference import evaluate_fits, reference_sequence
from emdb_core.evaluation.image_alignment import image_evidence
from emdb_core.evaluation.phone_alignment import align_phone_to_tag
from emdb_core.evaluation.protocols import pooled
from emdb_core.evaluation.report import TABLE1_METRICS, TABLE1_PAPER, paper_table, table1_rows, with_ground_truth
from emdb_core.evaluation.results_table import Results, from_table, merge, to_table
from emdb_core.evaluation.split_evaluation import FRAME_OF_SPLIT, evaluate_split, folder_sources, split_report
from emdb_core.ingest import layout
from emdb_core.ingest.layout import check_subject, sequence_key, split_sequence_key
from emdb_core.io.arkit_poses import read_arkit_poses
from emdb_core.io.record3d import R3DReader
from emdb_core.io.release_reader import load_sequence
from emdb_core.io.studio import read_studio_cameras
from emdb_core.render.plots import GROUND_TRUTH, line_plot_png, top_down_png

SUMMARY_COLUMNS = [("accuracy", "mpjpe_pa_mm", "MPJPE-PA [mm]"), ("accuracy", "mpjae_pa_deg", "MPJAE-PA [deg]"),
                   ("accuracy", "jitter_no_trans", "jitter, no transl."),
                   ("accuracy", "jitter_trans", "jitter, with transl."), ("image", "align_px", "2D align. [px]"),
                   ("image", "iou_pct", "IoU [%]"), ("camera", "mpjpe_mm", "MPJPE (camera) [mm]"),
                   ("camera", "mve_mm", "MVE (camera) [mm]"), ("global", "w_mpjpe100_mm", "W-MPJPE100 [mm]"),
                   ("global", "root_error_mm", "root error [mm]")]
SUMMARY_HEADER = ["fit"] + [label for _, _, label in SUMMARY_COLUMNS]


def summary(results: Results, methods: list[str]) -> pd.DataFrame:
    """Per method: accuracy (both jitter conventions), camera-relative and global headline numbers;
    then the ground truth's own jitters (columns :data:`SUMMARY_HEADER`)."""
    means = {key: {k: v[0] for k, v in pooled(r).items()} for key, r in results.items()}
    rows = [[m] + [means.get((protocol, m), {}).get(k, float("nan")) for protocol, k, _ in SUMMARY_COLUMNS]
            for m in methods if ("accuracy", m) in results]
    if rows:
        truth = means["accuracy", rows[0][0]]
        rows.append([GROUND_TRUTH] + [truth.get(f"{k}_gt", float("nan")) if k.startswith("jitter") else float("nan")
                                      for _, k, _ in SUMMARY_COLUMNS])
    return pd.DataFrame(rows, columns=SUMMARY_HEADER)


@dg.asset(
    group_name="evaluation",
    code_version="6",
    partitions_def=sequence_partitions,
    deps=[raw_ground_truth, body_model_files, *EVALUATED_FITS],
    automation_condition=FOLLOWS_INPUTS,
    io_manager_key="table_io_manager",
)
def sequence_evaluation(context: dg.AssetExecutionContext, roots: CaptureRoots,
                        body_model: BodyModelResource) -> dg.MaterializeResult:
    """Every fit of the sequence that exists (stages 1 and 2, the ablations, stage 2 smoothed,
    stage 3 and EMP) against its studio ground truth: accuracy (Table 1), camera-relative (Table 3;
    world fits moved into the phone's estimated cameras), global (EMDB2) and image-alignment
    protocols. A sequence without ground truth gets an empty table."""
    key = context.partition_key
    p = sequence_paths(roots, key)
    truth = p["ground_truth"].parent
    version = input_aware_version(context, roots.fingerprint(truth) if truth.is_dir() else "none")
    if not p["ground_truth"].is_file():
        return dg.MaterializeResult(value=to_table({}), data_version=version,
                                    metadata={"ground_truth": f"none at {p['ground_truth']}"})
    ref = load_sequence(p["ground_truth"].parent)
    model_for = body_model.loader()
    image = image_evidence(p["raw"], ref)
    fits = {name: fit_sequence(roots, key, name) for name in FIT_NAMES if fit_exists(roots, key, name)}
    results = evaluate_fits(ref, fits, model_for, image.release.T_cam_world, image)
    context.log.info(f"{key}: evaluated {len(fits)} fits on {int(ref['good_frames_mask'].sum())} good frames")
    good = ref["good_frames_mask"]
    curves = []
    for name in fits:
        err = results["accuracy", name][0].per_frame["mpjpe_pa_mm"]
        curves.append((np.arange(len(err)), err, name))
    def ground_xz(seq):
        return pose(seq.select(good), model_for).joints[:, 0][:, [0, 2]]

    paths = [(ground_xz(reference_sequence(ref)[0]), GROUND_TRUTH)]
    paths += [(ground_xz(fits[name]), name) for name in ("stage2_fit", RELEASED_FIT)
              if name in fits]
    pictures = Pictures.of_context(roots.outputs, context)
    return dg.MaterializeResult(value=to_table(results), data_version=version, metadata={
        "good_frames": int(good.sum()), "body_model": body_model.describe(),
        "fits": ", ".join(fits), "summary": table(summary(results, FIT_NAMES)),
        **pictures("mpjpe_pa_per_frame", line_plot_png(curves, "MPJPE-PA per good frame", "good frame",
                                                       "MPJPE-PA [mm]"), "MPJPE-PA per frame"),
        **pictures("root_trajectory_top_down", top_down_png(paths, "root, world x-z"), "trajectories")})


REPORTS = {FOLDER_KEY: "reports"}


@dg.asset(group_name="evaluation", code_version="1", automation_condition=FOLLOWS_INPUTS,
          io_manager_key="table_io_manager",
          metadata=REPORTS)
def accuracy_report(context: dg.AssetExecutionContext, roots: CaptureRoots, body_model: BodyModelResource,
                    sequence_evaluation: dict[str, pa.Table]) -> dg.MaterializeResult:
    """Paper Table 1: MPJPE-PA, MPJAE-PA and jitter of every stage on all studio (MVS) sequences
    with ground truth, pooled over their good frames, with the paper's figures beside. The table
    holds the studio sequences' results; ``left_out`` names the sequences without an evaluation, and
    why."""
    results = merge([from_table(t) for k, t in sequence_evaluation.items() if location(roots, k) == "MVS"])
    ours = table1_rows(results, FIT_NAMES)
    n_seq = len(results.get(("accuracy", FIT_NAMES[0]), []))
    frames = sum(len(r.per_frame["mpjpe_pa_mm"]) for r in results.get(("accuracy", FIT_NAMES[0]), []))
    md = paper_table("Accuracy against the studio ground truth (paper Table 1)", TABLE1_METRICS,
                     with_ground_truth(ours), TABLE1_PAPER,
                     f"{n_seq} studio sequences, {frames} frames. Ground truth: the capture simulator's, in the role "
                     f"of the paper's multi-view studio. Body model: {body_model.describe()}.")
    out = roots.reports / "accuracy_report.md"
    atomic_write_bytes(out, md.encode())
    context.log.info("\n" + md)
    return dg.MaterializeResult(value=to_table(results), metadata={
        "report": dg.MetadataValue.md(md), "sequences": n_seq, "frames": frames, "body_model": body_model.describe(),
        "markdown": dg.MetadataValue.path(str(out)), "left_out": left_out_table(context, sequence_evaluation)[1]})


class SplitEvaluationConfig(dg.Config):
    """``reference``: "release" (the published EMDB pickles, as the public evaluation code) or
    "ground_truth" (the studio/simulator truth in the same format)."""

    reference: Literal["release", "ground_truth"] = "release"


def _split_evaluation(context: dg.AssetExecutionContext, roots: CaptureRoots, body_model: BodyModelResource,
                      config: SplitEvaluationConfig, split: str, members: list[str]) -> dg.MaterializeResult:
    """:func:`emdb_core.evaluation.split_evaluation.evaluate_split` on the ``members`` of ``split``
    for our world fits (moved into the phone's cameras for EMDB1) and every external method under
    ``roots.predictions``; the report goes to ``reports/`` and the metadata."""
    model_for = body_model.loader()
    ref_root = roots.release if config.reference == "release" else roots.ground_truth
    ours = [n for n in FIT_NAMES if n != "stage1_fit" and not (config.reference == "release" and n == RELEASED_FIT)]

    def our_fit(fit: str, subject: str, sequence: str, n_frames: int) -> SmplSequence | None:
        key = sequence_key(subject, sequence)
        if not fit_exists(roots, key, fit):  # an ablation outside the studio: not fitted
            return None
        seq = fit_sequence(roots, key, fit)
        if FRAME_OF_SPLIT[split] == "world":
            return seq
        return world_to_camera(
            seq, R3DReader(sequence_paths(roots, key)["raw"] / layout.PHONE_R3D).T_cam_world(), model_for
        )

    scored = predictions_version(roots)  # before reading it: a method dropped in meanwhile is new tomorrow
    sources = {fit: partial(our_fit, fit) for fit in ours} | folder_sources(roots.predictions)
    folders = [ref_root.joinpath(*split_sequence_key(key)) for key in members]
    results, skipped = evaluate_split(split, folders, sources, model_for)
    for line in skipped:
        context.log.warning(line)
    md = split_report(split, results, config.reference)
    name = {"emdb1": "baseline_evaluation", "emdb2": "global_evaluation"}[split]
    report = roots.reports / f"{name}.md"
    atomic_write_bytes(report, md.encode())
    context.log.info("\n" + md)
    return dg.MaterializeResult(value=to_table(results), metadata={
        "report": dg.MetadataValue.md(md), "reference": config.reference, "methods": sorted({m for _, m in results}),
        "skipped": len(skipped), "body_model": body_model.describe(), "markdown": dg.MetadataValue.path(str(report)),
        "predictions": scored})  # what the nightly schedule compares the folder with


@dg.asset(group_name="evaluation", code_version="2",
          deps=["emdb_release", body_model_files, method_predictions, *EVALUATED_FITS],
          io_manager_key="table_io_manager", metadata=REPORTS)
def baseline_evaluation(context: dg.AssetExecutionContext, config: SplitEvaluationConfig, roots: CaptureRoots,
                        body_model: BodyModelResource, emdb1_split: pa.Table) -> dg.MaterializeResult:
    """Paper Table 3: camera-relative MPJPE, MVE, MPJAE (each also PA) and jitter on EMDB1 for our
    fits and any external method's camera-frame predictions (project ``.npz`` or HybrIK layout);
    the same code as ``emdb-evaluate --split emdb1``."""
    return _split_evaluation(context, roots, body_model, config, "emdb1", split_members(emdb1_split))


@dg.asset(group_name="evaluation", code_version="2",
          deps=["emdb_release", body_model_files, method_predictions, *EVALUATED_FITS],
          io_manager_key="table_io_manager", metadata=REPORTS)
def global_evaluation(context: dg.AssetExecutionContext, config: SplitEvaluationConfig, roots: CaptureRoots,
                      body_model: BodyModelResource, emdb2_split: pa.Table) -> dg.MaterializeResult:
    """Global trajectories on EMDB2, both protocols (GLAMR 10 s windows; WHAM-style 100-frame
    chunks with RTE and foot sliding), root-trajectory error and loop drift; the same code as
    ``emdb-evaluate --split emdb2``."""
    return _split_evaluation(context, roots, body_model, config, "emdb2", split_members(emdb2_split))


@dg.asset(group_name="evaluation", code_version="1", partitions_def=subject_partitions, deps=[raw_phone_tag],
          automation_condition=FOLLOWS_INPUTS)
def phone_pose_accuracy(context: dg.AssetExecutionContext, roots: CaptureRoots) -> dg.MaterializeResult:
    """ARKit's phone poses against an Apriltag on the phone tracked by the studio cameras, after
    solving the ARKit-to-studio transform and the phone-to-tag offset (paper: 1.8 ± 0.9 cm,
    0.4 ± 0.2 deg on a 15 s sequence)."""
    subject = check_subject(context.partition_key)
    folder = roots.raw / subject / layout.PHONE_TAG_DIR
    meta = read_recording_meta(folder)
    cams = read_studio_cameras(roots.raw / subject / layout.STUDIO_DIR / layout.CAMERAS_JSON)
    n = int(meta["n_frames"])

    def progress(i: int, total: int) -> None:
        if i % 50 == 0 or i == total:
            context.log.info(f"tracking the phone's tag: frame {i}/{total}")

    track = track_tags(
        folder / layout.IMAGES_DIR, cams, n, [int(meta["phone_tag_id"])], float(meta["tag_size_m"]), progress
    )
    T_arkit_phone = read_arkit_poses(folder / layout.ARKIT_POSES_JSON, n)
    a = align_phone_to_tag(T_arkit_phone, track.T_world_tag[:, 0])
    arrays = {"T_world_arkit": a.T_world_arkit, "R_offset": a.R_offset, "t_offset": a.t_offset,
              "pos_err_m": a.pos_err_m, "rot_err_deg": a.rot_err_deg, "frames": a.frames}
    phone_world = (a.T_world_arkit @ T_arkit_phone[a.frames])[:, :3, 3]
    tag_world = track.T_world_tag[a.frames, 0, :3, 3]
    return dg.MaterializeResult(value=arrays, data_version=input_aware_version(context, roots.fingerprint(folder)),
                                metadata={"frames_tracked": len(a.frames),
        "position_error_cm": f"{100 * a.pos_err_m.mean():.2f} ± {100 * a.pos_err_m.std():.2f} (paper 1.8 ± 0.9)",
        "rotation_error_deg": f"{a.rot_err_deg.mean():.2f} ± {a.rot_err_deg.std():.2f} (paper 0.4 ± 0.2)",
        "position_error_mean_m": float(a.pos_err_m.mean()), "rotation_error_mean_deg": float(a.rot_err_deg.mean()),
        **Pictures.of_context(roots.outputs, context)(
            "tracks_top_down", top_down_png([(tag_world[:, [0, 2]], GROUND_TRUTH + " (studio's Apriltag)"),
                                             (phone_world[:, [0, 2]], "ARKit, aligned")], "phone, studio x-z"),
            "phone tracks")})
