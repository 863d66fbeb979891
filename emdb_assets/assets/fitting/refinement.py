"""What stands between stage 2 and the release, per sequence, and EMP itself.

- ``stage3_fit``: the paper's stage 3 (E_S3), a graph of one step per chunk: the plan, the chunk
  fits side by side, the merge, with the silhouette IoU of stage 2 and stage 3; its preset follows
  the device (``Stage3Resource``);
- ``temporal_fit``: stage 2 refined over time, each frame weighed by its E_S2 curvature, the
  motion by its jerk (:mod:`emdb_core.fitting.temporal`), about 0.08 s per frame on the CPU;
- ``emp_fit``: the chosen refinement after the light Savitzky-Golay smoothing: EMP, the released fit.

:data:`REFINEMENT` chooses which of the two EMP is made from and which the sequence level
materialises (``EMDB_REFINEMENT``: ``temporal`` or ``stage3``; unset: ``stage3`` where
``EMDB_DEVICE`` is a GPU, else ``temporal``, because stage 3's CPU preset raises the jitter it should
lower, ``docs/refinement.md``). :data:`EVALUATED_FITS` lists every fit, in the order of Table 1.
"""

import dagster as dg
import numpy as np
import pandas as pd

from emdb_assets.assets.fitting.stages import (
    FIT_ASSETS,
    FitConfig,
    checked_fit,
    fit_metadata,
    fit_pictures,
    smoothed_fit,
)
from emdb_assets.assets.raw import body_model_files
from emdb_assets.automation import FOLLOWS_INPUTS
from emdb_assets.fit_checks import (
    SILHOUETTE,
    check_outputs,
    failure_lines,
    fit_check_specs,
    fit_checks,
    silhouette_check,
)
from emdb_assets.metadata import Pictures, table
from emdb_assets.partitions import sequence_partitions
from emdb_assets.paths import sequence_paths
from emdb_assets.resources import DEVICE_POOL, BodyModelResource, CaptureRoots, Stage3Resource
from emdb_assets.settings import REFINEMENTS, SETTINGS
from emdb_core.body.sequence import SmplSequence
from emdb_core.calibration.shape import SubjectShape
from emdb_core.calibration.skin_offsets import SkinOffsets
from emdb_core.fitting.inputs import sequence_inputs
from emdb_core.fitting.stage3.chunks import chunk_ranges, merge_chunks
from emdb_core.fitting.stage3.optimise import TERMS, ChunkResult, fit_chunk
from emdb_core.fitting.temporal import refine_in_time
from emdb_core.io.images import encode_image
from emdb_core.render.plots import line_plot_png
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.sync.streams import SyncedStreams

REFINED = {name: f"{name}_fit" for name in REFINEMENTS}  # EMDB_REFINEMENT -> the asset EMP smooths

IOU_KINDS = ("iou_stage2", "iou_mesh", "iou_render")
PRESET_KEY = "preset"  # stage3_fit's metadata entry naming the preset that made it
NAME = "stage3_fit"
CHECKS = fit_check_specs(NAME, world=True, extra=(SILHOUETTE,))
CHECK_OUTS = [spec.get_python_identifier() for spec in CHECKS]  # the graph's outputs of its checks


@dg.op(out=dg.DynamicOut(dict, io_manager_key="step_io_manager"))
def stage3_plan(context: dg.OpExecutionContext, stage3: Stage3Resource, body_model: BodyModelResource,
                stage2_fit: SmplSequence):
    """One dynamic output per chunk of frames: {"range": [start, stop)}."""
    cfg = stage3.config(body_model.device)
    ranges = chunk_ranges(stage2_fit.n_frames, cfg.chunk_frames, cfg.chunk_overlap)
    context.log.info(f"stage 3 on {stage2_fit.n_frames} frames in {len(ranges)} chunks: {ranges}")
    for start, stop in ranges:
        yield dg.DynamicOutput({"range": np.array([start, stop])}, mapping_key=f"frames_{start:05d}_{stop:05d}")


@dg.op(out=dg.Out(dict, io_manager_key="step_io_manager"), pool=DEVICE_POOL)
def stage3_chunk(context: dg.OpExecutionContext, roots: CaptureRoots, body_model: BodyModelResource,
                 stage3: Stage3Resource, chunk: dict, stage2_fit: SmplSequence) -> dict:
    """E_S3 on one chunk (its own networks), initialised with stage 2."""
    start, stop = (int(x) for x in chunk["range"])
    cfg = stage3.config(body_model.device)
    raw = sequence_paths(roots, context.partition_key)["raw"]
    result = fit_chunk(body_model.load(stage2_fit.gender), stage2_fit, raw, start, stop, cfg, context.log.info)
    context.log.info(f"chunk [{start}, {stop}) done in {result.fit.stats['seconds']:.0f} s; IoU stage 2 mesh "
                     f"{result.iou_stage2.mean():.3f}, stage 3 mesh {result.iou_mesh.mean():.3f}, "
                     f"rendered {result.iou_render.mean():.3f}")
    return result.arrays()


def _curves_png(results: list[ChunkResult]) -> bytes:
    """Each weighted E_S3 term per epoch, the mean over the chunks, on one log scale."""
    mean = {k: np.mean([r.curves[k] for r in results], axis=0) for k in TERMS}
    epochs = np.arange(1, len(mean["total"]) + 1)
    series = [(epochs, v, k) for k, v in mean.items() if np.ptp(v) > 0]
    return line_plot_png(series, f"E_S3 terms per epoch (mean of {len(results)} chunks)", "epoch", "weighted loss",
                         log_y=True)


@dg.op(out={"result": dg.Out(), **{name: dg.Out(is_required=False) for name in CHECK_OUTS}})
def stage3_merge(context: dg.OpExecutionContext, roots: CaptureRoots, stage3: Stage3Resource,
                 body_model: BodyModelResource, chunks: list[dict], stage2_fit: SmplSequence):
    """The chunks cross-faded into one fit of the sequence, with the preset, the IoU of every
    evaluated frame, the loss curves and the middle chunk's rendered frame in the metadata, and
    the fit's checks (:mod:`emdb_assets.fit_checks`, with stage 3's silhouette against stage 2's)."""
    results = sorted((ChunkResult.from_arrays(c) for c in chunks), key=lambda r: r.start)
    fit = merge_chunks([(r.start, r.fit) for r in results], stage2_fit.n_frames)
    ious = {k: np.concatenate([getattr(r, k) for r in results]) for k in IOU_KINDS}
    value = {**fit.arrays(), "iou_frames": np.concatenate([r.eval_frames for r in results]), **ious}
    preview = results[len(results) // 2]
    iou = pd.DataFrame([[name, float(ious[k].mean()), float(ious[k].min())] for k, name in
                        zip(IOU_KINDS, ("stage 2 mesh", "stage 3 mesh", "stage 3 rendered human"))],
                       columns=["silhouette vs person mask", "mean IoU", "min IoU"])
    model = body_model.load(fit.gender)
    key = context.partition_key
    pictures = Pictures.of(roots.outputs, NAME, key)
    checks = fit_checks(roots, key, NAME, fit, "stage3", model,
                        extra={SILHOUETTE: silhouette_check(ious["iou_stage2"], ious["iou_mesh"])})
    check_results, failed = check_outputs(NAME, checks, lambda check: roots.accepts(key, NAME, check))
    for line in failure_lines(NAME, key, checks):
        context.log.error(line)
    yield dg.Output(value, output_name="result", metadata={
        "frames": fit.n_frames, "chunks": len(results), PRESET_KEY: stage3.describe(body_model.device),
        "body_model": model.describe(), **failed, **fit_pictures(roots, key, fit, model, pictures),
        "silhouette_iou": table(iou), **pictures("loss_curves", _curves_png(results), "E_S3 per epoch"),
        **pictures("rendered_frame", encode_image(preview.preview),
                   f"frame {preview.preview_frame}: input, human, background, composite"),
        "seconds": float(sum(r.fit.stats.get("seconds", 0.0) for r in results)),
        **{f"final_{k}": float(np.mean([r.curves[k][-1] for r in results])) for k in TERMS}})
    yield from check_results


@dg.graph_asset(group_name="fitting", partitions_def=sequence_partitions,
                code_version=SETTINGS.versioned("3", "device", "stage3_preset", "stage3_epochs", "stage3_chunk_frames"),
                automation_condition=FOLLOWS_INPUTS,
                check_specs=CHECKS)
def stage3_fit(stage2_fit):
    """Ω^S3: the neural implicit human and background fitted to the phone's RGB frames and person
    masks jointly with the SMPL poses, chunk by chunk (one step each), merged. Follows the body
    model through stage 2 (a graph asset takes no plain dependencies)."""
    fits = stage3_plan(stage2_fit).map(lambda chunk: stage3_chunk(chunk, stage2_fit))
    merged = stage3_merge(fits.collect(), stage2_fit)
    return {"result": merged.result, **{name: getattr(merged, name) for name in CHECK_OUTS}}


@dg.asset(group_name="fitting", code_version=SETTINGS.versioned("1", "device"), partitions_def=sequence_partitions,
          deps=[body_model_files],
          automation_condition=FOLLOWS_INPUTS, pool=DEVICE_POOL,
          check_specs=fit_check_specs("temporal_fit", world=True))
def temporal_fit(context: dg.AssetExecutionContext, config: FitConfig, roots: CaptureRoots,
                 body_model: BodyModelResource, stage1_fit: SmplSequence, stage2_fit: SmplSequence,
                 synced_streams: SyncedStreams, subject_shape: SubjectShape, skin_to_sensor_offsets: SkinOffsets):
    """Ω^T: stage 2 refined over time, world frame: each frame keeps what its own E_S2 curvature
    holds, a minimum-jerk prior on the joints and landmarks settles the rest (the prior's weight
    from the error model, :mod:`emdb_core.fitting.temporal`)."""
    raw = sequence_paths(roots, context.partition_key)["raw"]
    inputs = sequence_inputs(raw, synced_streams, subject_shape, skin_to_sensor_offsets, config.max_points)
    model = body_model.load(inputs.gender)
    fit = refine_in_time(BodySensors(model), inputs, stage1_fit, stage2_fit, log=context.log.info)
    moved = np.linalg.norm(fit.trans - stage2_fit.trans, axis=1)
    return checked_fit(context, roots, fit, "stage2", model, {
        **fit_metadata(fit, "temporal refinement", Pictures.of_context(roots.outputs, context)),
        "max_translation_change_mm": 1000 * float(moved.max())},
        (inputs.points_world, inputs.n_points))


def emp_asset(refinement: str) -> dg.AssetsDefinition:
    """``emp_fit`` made from the ``refinement`` of :data:`REFINED`."""
    source = REFINED[refinement]

    @dg.asset(name="emp_fit", group_name="fitting", code_version=f"3-{refinement}", partitions_def=sequence_partitions,
              automation_condition=FOLLOWS_INPUTS, check_specs=fit_check_specs("emp_fit", world=True),
              ins={"refined": dg.AssetIn(source)},
              description=f"The final EMP fit: {source} after the light Savitzky-Golay smoothing (window 7, order 2).")
    def _emp(context: dg.AssetExecutionContext, roots: CaptureRoots, body_model: BodyModelResource,
             refined: SmplSequence):
        return smoothed_fit(context, roots, body_model, refined)

    return _emp


REFINEMENT = SETTINGS.refinement
emp_fit = emp_asset(REFINEMENT)
REFINEMENT_ASSETS = [temporal_fit if REFINEMENT == "temporal" else stage3_fit, emp_fit]  # in the definitions
EVALUATED_FITS = [*FIT_ASSETS, *REFINEMENT_ASSETS]  # the evaluation's lineage
# every fit a sequence may have, in Table 1's order: the refinement not chosen may have been made by
# hand (stage3_chain) or before a switch, and is evaluated where it exists
FIT_NAMES = [*(a.key.to_user_string() for a in FIT_ASSETS), NAME, temporal_fit.key.to_user_string(), "emp_fit"]


def stage3_chain() -> list[dg.AssetsDefinition]:
    """Stage 3 and EMP made from it, the paper's chain, whichever :data:`REFINEMENT` is (for
    whoever runs it outside the definitions: the stage 3 benchmark and tests)."""
    return [stage3_fit, emp_fit if REFINEMENT == "stage3" else emp_asset("stage3")]
