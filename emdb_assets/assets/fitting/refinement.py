"""Stage 3 assets per sequence: ``stage3_fit`` (E_S3, a graph of one step per chunk: the plan, the
chunk fits side by side, the merge, with the silhouette IoU of stage 2 and stage 3) and ``emp_fit``
(stage 3 after the light Savitzky-Golay smoothing: EMP, the released fit). Both follow their
inputs like the other fits; the stage 3 preset follows the device (``Stage3Resource``).
:data:`EVALUATED_FITS` lists every fit, in the order of the paper's Table 1."""

import dagster as dg
import numpy as np

from emdb_assets.assets.fitting.stages import FIT_ASSETS, fit_pictures, smoothed_fit
from emdb_assets.automation import EAGER
from emdb_assets.fit_checks import (
    SILHOUETTE,
    check_outputs,
    failure_lines,
    fit_check_specs,
    fit_checks,
    silhouette_check,
)
from emdb_assets.metadata import markdown_table, png_md
from emdb_assets.partitions import sequence_partitions
from emdb_assets.paths import sequence_paths
from emdb_assets.resources import BodyModelResource, CaptureRoots, Stage3Resource
from emdb_core.body.sequence import SmplSequence
from emdb_core.fitting.stage3.chunks import chunk_ranges, merge_chunks
from emdb_core.fitting.stage3.optimise import TERMS, ChunkResult, fit_chunk
from emdb_core.io.images import encode_image
from emdb_core.render.plots import line_plot_png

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


@dg.op(out=dg.Out(dict, io_manager_key="step_io_manager"))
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
    rows = [[name, float(ious[k].mean()), float(ious[k].min())] for k, name in
            zip(IOU_KINDS, ("stage 2 mesh", "stage 3 mesh", "stage 3 rendered human"))]
    model = body_model.load(fit.gender)
    key = context.partition_key
    checks = fit_checks(roots, key, NAME, fit, "stage3", model,
                        extra={SILHOUETTE: silhouette_check(ious["iou_stage2"], ious["iou_mesh"])})
    check_results, failed = check_outputs(NAME, checks, lambda check: roots.accepts(key, NAME, check))
    for line in failure_lines(NAME, key, checks):
        context.log.error(line)
    yield dg.Output(value, output_name="result", metadata={
        "frames": fit.n_frames, "chunks": len(results), PRESET_KEY: stage3.describe(body_model.device),
        "body_model": model.describe(), **failed, **fit_pictures(roots, context.partition_key, fit, model),
        "silhouette_iou": markdown_table(["silhouette vs person mask", "mean IoU", "min IoU"], rows),
        "loss_curves": png_md(_curves_png(results), "E_S3 per epoch"),
        "rendered_frame": png_md(encode_image(preview.preview),
                                 f"frame {preview.preview_frame}: input, human, background, composite"),
        "seconds": float(sum(r.fit.stats.get("seconds", 0.0) for r in results)),
        **{f"final_{k}": float(np.mean([r.curves[k][-1] for r in results])) for k in TERMS}})
    yield from check_results


@dg.graph_asset(group_name="fitting", code_version="3", partitions_def=sequence_partitions, automation_condition=EAGER,
                check_specs=CHECKS)  # 3: the fit carries its gender
def stage3_fit(stage2_fit):
    """Ω^S3: the neural implicit human and background fitted to the phone's RGB frames and person
    masks jointly with the SMPL poses, chunk by chunk (one step each), merged. Follows the body
    model through stage 2 (a graph asset takes no plain dependencies)."""
    fits = stage3_plan(stage2_fit).map(lambda chunk: stage3_chunk(chunk, stage2_fit))
    merged = stage3_merge(fits.collect(), stage2_fit)
    return {"result": merged.result, **{name: getattr(merged, name) for name in CHECK_OUTS}}


@dg.asset(group_name="fitting", code_version="2", partitions_def=sequence_partitions, automation_condition=EAGER,
          check_specs=fit_check_specs("emp_fit", world=True))  # 2: the fit carries its gender
def emp_fit(context: dg.AssetExecutionContext, roots: CaptureRoots, body_model: BodyModelResource,
            stage3_fit: SmplSequence):
    """The final EMP fit: stage 3 after the light Savitzky-Golay smoothing (window 7, order 2)."""
    return smoothed_fit(context, roots, body_model, stage3_fit)


REFINEMENT_ASSETS = [stage3_fit, emp_fit]
EVALUATED_FITS = [*FIT_ASSETS, *REFINEMENT_ASSETS]
FIT_NAMES = [a.key.to_user_string() for a in EVALUATED_FITS]
