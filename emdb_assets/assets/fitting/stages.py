"""Fitting assets per sequence: stage 1 (EM-local), stage 2 in the world and its two ablations
(by default on the studio sequences only, the ones Table 1 evaluates), and the smoothed stage 2.
Each fit is a :class:`~emdb_core.body.sequence.SmplSequence` stored as ``.npz`` by the array IO
manager; the synced streams, the subject's shape and skin-to-sensor offsets and stage 1 come in as
inputs.
"""

from dataclasses import replace

import dagster as dg
import numpy as np
import pandas as pd

from emdb_assets.assets.raw import body_model_files
from emdb_assets.automation import FOLLOWS_INPUTS
from emdb_assets.fit_checks import check_outputs, failure_lines, fit_check_specs, fit_checks
from emdb_assets.io_managers import artefact_path
from emdb_assets.metadata import Pictures, overlay_png, table
from emdb_assets.partitions import sequence_partitions
from emdb_assets.paths import location, sequence_paths
from emdb_assets.resources import DEVICE_POOL, BodyModelResource, CaptureRoots
from emdb_assets.settings import SETTINGS
from emdb_core.body.model import BodyModel
from emdb_core.body.sequence import SmplSequence
from emdb_core.calibration.shape import SubjectShape
from emdb_core.calibration.skin_offsets import SkinOffsets
from emdb_core.fitting.checks import Check
from emdb_core.fitting.inputs import DEPTH_POINTS, sequence_inputs
from emdb_core.fitting.smoothing import smooth_fit
from emdb_core.fitting.stage1 import Stage1Config, fit_stage1
from emdb_core.fitting.stage2 import Stage2Config, ablation, fit_stage2
from emdb_core.render.plots import line_plot_png
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.sync.streams import SyncedStreams


class FitConfig(dg.Config):
    """The depth points kept per frame, and whether stage 2's ablations are fitted on every
    sequence or (default) only on the studio (MVS) sequences, the only ones whose accuracy Table 1
    reports. The solver mode is a setting (``EMDB_FIT_MODE``, :mod:`emdb_assets.settings`), in the
    fits' code versions."""

    max_points: int = DEPTH_POINTS
    ablations_outside_studio: bool = False


def fit_metadata(fit: SmplSequence, title: str, pictures: Pictures) -> dict:
    """Energies per term, solver facts and a plot of the per-frame terms (fits with energies)."""
    energies = pd.DataFrame([[k, float(v.sum()), float(v.mean()), float(v.max())] for k, v in fit.energies.items()],
                            columns=["term", "sum", "mean per frame", "max"])
    frames = np.arange(fit.n_frames)
    series = [(frames, v, k) for k, v in fit.energies.items() if np.ptp(v) > 0]
    meta = {"frames": fit.n_frames, "objective": fit.objective, "energies": table(energies),
            **{k: float(v) for k, v in fit.stats.items()}}
    if series:
        meta |= pictures("residuals_per_frame", line_plot_png(series, f"{title}: weighted terms per frame", "frame",
                                                              "weighted energy", log_y=True), "residuals")
    return meta


def checked_fit(
    context: dg.AssetExecutionContext,
    roots: CaptureRoots,
    fit: SmplSequence,
    stage: str,
    model: BodyModel,
    metadata: dict,
    points: tuple[np.ndarray, np.ndarray] | None = None,
) -> dg.MaterializeResult[SmplSequence]:
    """A fit asset's result: the fit, its metadata with the body model, and its checks
    (:mod:`emdb_assets.fit_checks`; ``points`` the depth points the fit loaded, if any)."""
    name, key = context.asset_key.to_user_string(), context.partition_key
    checks = fit_checks(roots, key, name, fit, stage, model, points)
    results, failed = check_outputs(name, checks, lambda check: roots.accepts(key, name, check))
    for line in failure_lines(name, key, checks):
        context.log.error(line)
    return dg.MaterializeResult(
        value=fit,
        metadata={
            **metadata,
            **fit_pictures(roots, context.partition_key, fit, model, Pictures.of_context(roots.outputs, context)),
            "body_model": model.describe(),
            **failed,
        },
        check_results=results,
    )


def not_fitted(roots: CaptureRoots, key: str, name: str, reason: str) -> dg.MaterializeResult:
    """The materialisation of fit ``name`` that was not fitted for sequence ``key`` (``reason``):
    no artefact (an earlier one is removed, so nothing evaluates it), every check not evaluated."""
    artefact_path(roots.outputs, name, key, "sequence", "npz").unlink(missing_ok=True)
    figures = {"evaluated": f"no: not fitted ({reason})"}
    results, failed = check_outputs(
        name, {spec.name: Check(True, figures) for spec in fit_check_specs(name, world=True)}
    )
    return dg.MaterializeResult(metadata={"fitted": f"no: {reason}", **failed}, check_results=results)


def fit_pictures(roots: CaptureRoots, key: str, fit: SmplSequence, model: BodyModel, pictures: Pictures) -> dict:
    """The middle frame's overlay of a finite world-frame fit (an EM-local one has no camera)."""
    if fit.frame != "world" or not fit.finite():
        return {}
    return pictures("overlay", *overlay_png(sequence_paths(roots, key)["raw"], model, fit.poses_root, fit.poses_body,
                                            fit.trans, fit.betas))


def fit_version(code_version: str, mode: str) -> str:
    """The code version of a stage fitted in solver ``mode`` on the configured device."""
    return replace(SETTINGS, fit_mode=mode).versioned(code_version, "fit_mode", "device")


def stage1_asset(mode: str = SETTINGS.fit_mode) -> dg.AssetsDefinition:
    """The stage 1 asset with the solver ``mode`` (the definitions': ``EMDB_FIT_MODE``)."""

    @dg.asset(name="stage1_fit", group_name="fitting", code_version=fit_version("4", mode),
              partitions_def=sequence_partitions, deps=[body_model_files], automation_condition=FOLLOWS_INPUTS,
              pool=DEVICE_POOL, check_specs=fit_check_specs("stage1_fit", world=False))
    def _stage1(context: dg.AssetExecutionContext, roots: CaptureRoots, body_model: BodyModelResource,
                synced_streams: SyncedStreams, subject_shape: SubjectShape, skin_to_sensor_offsets: SkinOffsets):
        """Ω^S1: SMPL fitted to the EM measurements in EM-local space (E_rec + E_bp, all frames)."""
        raw = sequence_paths(roots, context.partition_key)["raw"]
        inputs = sequence_inputs(raw, synced_streams, subject_shape, skin_to_sensor_offsets, max_points=0)  # no depth
        context.log.info(f"stage 1 ({mode}) on {inputs.n_frames} frames")
        model = body_model.load(inputs.gender)
        fit = fit_stage1(BodySensors(model), inputs, Stage1Config(mode=mode), context.log.info)
        return checked_fit(context, roots, fit, "stage1", model, {
            **fit_metadata(fit, "stage 1", Pictures.of_context(roots.outputs, context)), "mode": mode})

    return _stage1


def stage2_asset(variant: str, mode: str = SETTINGS.fit_mode) -> dg.AssetsDefinition:
    """The stage 2 asset of one variant of :data:`emdb_core.fitting.stage2.ABLATIONS`, with the
    solver ``mode`` (the definitions': ``EMDB_FIT_MODE``)."""
    name = "stage2_fit" if variant == "full" else f"stage2_fit_{variant}"

    @dg.asset(
        name=name,
        group_name="fitting",
        code_version=fit_version("5" if variant == "full" else "6", mode),
        partitions_def=sequence_partitions,
        deps=[body_model_files],
        automation_condition=FOLLOWS_INPUTS,
        pool=DEVICE_POOL,
        check_specs=fit_check_specs(name, world=True),
        description=f"Ω^S2 in the world frame ({'all terms' if variant == 'full' else 'ablation ' + variant}"
        f"{'' if variant == 'full' else ', on studio sequences unless ablations_outside_studio'}).",
    )
    def _stage2(context: dg.AssetExecutionContext, config: FitConfig, roots: CaptureRoots,
                body_model: BodyModelResource, stage1_fit: SmplSequence, synced_streams: SyncedStreams,
                subject_shape: SubjectShape, skin_to_sensor_offsets: SkinOffsets):
        key = context.partition_key
        if variant != "full" and not config.ablations_outside_studio and location(roots, key) != "MVS":
            return not_fitted(roots, key, name, f"an ablation, fitted only on studio (MVS) sequences (Table 1); "
                              f"{key} was recorded at '{location(roots, key)}' (config ablations_outside_studio)")
        raw = sequence_paths(roots, key)["raw"]
        inputs = sequence_inputs(raw, synced_streams, subject_shape, skin_to_sensor_offsets, config.max_points)
        cfg = ablation(Stage2Config(mode=mode), variant)
        context.log.info(f"stage 2 {variant} ({mode}) on {inputs.n_frames} frames")
        model = body_model.load(inputs.gender)
        fit = fit_stage2(BodySensors(model), inputs, stage1_fit, cfg, context.log.info)
        context.log.info(f"stage 2 {variant} done in {fit.stats['seconds']:.1f} s")
        return checked_fit(context, roots, fit, "stage2", model, {
            **fit_metadata(fit, name, Pictures.of_context(roots.outputs, context)), "mode": mode},
                           (inputs.points_world, inputs.n_points))

    return _stage2


stage1_fit = stage1_asset()
stage2_fits = [stage2_asset(v) for v in ("full", "no_rec", "no_prior")]


def smoothed_fit(context: dg.AssetExecutionContext, roots: CaptureRoots, body_model: BodyModelResource,
                 fit: SmplSequence) -> dg.MaterializeResult[SmplSequence]:
    """The light Savitzky-Golay smoothing (window 7, order 2) of ``fit``, checked."""
    smoothed = smooth_fit(fit)
    step = np.linalg.norm(np.diff(smoothed.trans, axis=0), axis=1)
    raw_step = np.linalg.norm(np.diff(fit.trans, axis=0), axis=1)
    return checked_fit(context, roots, smoothed, "smoothed", body_model.load(fit.gender), {
        "frames": smoothed.n_frames,
        "mean_translation_change_mm": 1000 * float(np.abs(smoothed.trans - fit.trans).mean()),
        "frame_to_frame_step_mm_before": 1000 * float(raw_step.mean()),
        "frame_to_frame_step_mm_after": 1000 * float(step.mean())})


@dg.asset(group_name="fitting", code_version="2", partitions_def=sequence_partitions,
          automation_condition=FOLLOWS_INPUTS,
          check_specs=fit_check_specs("stage2_smoothed", world=True))
def stage2_smoothed(context: dg.AssetExecutionContext, roots: CaptureRoots, body_model: BodyModelResource,
                    stage2_fit: SmplSequence):
    """Stage 2 after the light Savitzky-Golay smoothing (window 7, order 2)."""
    return smoothed_fit(context, roots, body_model, stage2_fit)


FIT_ASSETS = [stage1_fit, *stage2_fits, stage2_smoothed]  # with stage 3 and EMP: refinement.EVALUATED_FITS
