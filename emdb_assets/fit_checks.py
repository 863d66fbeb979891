"""Asset checks of every fit (stage 1, stage 2 and its ablations, stage 2 smoothed, stage 3, EMP),
run inside the fit's own step (:mod:`emdb_core.fitting.checks` holds the checks and their bounds).

Blocking: finite and bounded parameters and energies, the body near its depth points (world-frame
fits), the joints within their range, and for stage 3 a silhouette IoU not below stage 2's. A
failed blocking check stops everything downstream in the same run, and :func:`release_gate`
refuses to release a sequence whose fits' latest materialisations failed one, whichever run made
them. Not blocking: MPJPE-PA against the studio ground truth where the sequence has one, with the
paper's Table 1 figure of that fit as the threshold.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import dagster as dg
import numpy as np

from emdb_assets.partitions import sequence_keys, sequence_partitions
from emdb_assets.paths import sequence_paths
from emdb_assets.resources import CaptureRoots
from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import SmplSequence
from emdb_core.evaluation.against_reference import evaluate_accuracy
from emdb_core.evaluation.report import TABLE1_PAPER
from emdb_core.fitting.checks import (
    Check,
    depth_distances_m,
    finite_and_bounded,
    near_depth_points,
    within_joint_limits,
)
from emdb_core.fitting.inputs import phone_point_clouds
from emdb_core.io.release_reader import load_sequence

FINITE, JOINTS, DEPTH, STUDIO, SILHOUETTE = ("finite_and_bounded", "within_joint_limits", "near_depth_points",
                                             "studio_accuracy", "silhouette_not_worse")
DESCRIPTIONS = {
    FINITE: "parameters and energies finite, each frame's weighted energy and root step within the 99.9th "
            "percentile of their error model (docs/checks.md)",
    JOINTS: "at most 2.3 % of the frames with a knee or elbow beyond its human range of motion by more than 17°",
    DEPTH: "on 95 % of the frames the person's depth points lie within 60 mm (median) of the body",
    STUDIO: "MPJPE-PA against the studio ground truth at most the paper's Table 1 figure (sequences with one)",
    SILHOUETTE: "stage 3's mean silhouette IoU with the person masks not below stage 2's (0.01 tolerance)",
}
FAILED_KEY = "failed_blocking_checks"  # fit metadata entry that release_gate reads
ACCEPTED_KEY = "accepted_checks"  # fit metadata entry: failed blocking checks a person accepted (CaptureRoots)
CHECK_POINTS = 100  # depth points per frame for the depth check (fits that did not load their own)
SILHOUETTE_TOLERANCE = 0.01


def fit_check_specs(name: str, world: bool, extra: tuple[str, ...] = ()) -> list[dg.AssetCheckSpec]:
    """The checks of fit asset ``name`` (the depth check for world-frame fits; ``extra`` ones), per
    sequence: each partition's result is its own in the UI and the instance."""
    names = [FINITE, JOINTS, *([DEPTH] if world else []), *extra, STUDIO]
    return [dg.AssetCheckSpec(n, asset=name, blocking=n != STUDIO, description=DESCRIPTIONS[n],
                              partitions_def=sequence_partitions) for n in names]


def _studio(roots: CaptureRoots, key: str, name: str, fit: SmplSequence, model: BodyModel, finite: bool) -> Check:
    truth = sequence_paths(roots, key)["ground_truth"]
    if not truth.is_file():
        return Check(True, {"evaluated": "no: the sequence has no studio ground truth"})
    if not finite:
        return Check(False, {"evaluated": "no: the fit is not finite"})
    threshold = TABLE1_PAPER.get(name, TABLE1_PAPER["stage2_fit"])[0][0]
    metrics = evaluate_accuracy(load_sequence(truth.parent), fit, lambda gender: model)
    mpjpe_pa = float(np.mean(metrics.per_frame["mpjpe_pa_mm"]))
    return Check(mpjpe_pa <= threshold, {"mpjpe_pa_mm": mpjpe_pa, "paper_mpjpe_pa_mm": threshold})


def fit_checks(roots: CaptureRoots, key: str, name: str, fit: SmplSequence, stage: str, model: BodyModel,
               points: tuple[np.ndarray, np.ndarray] | None = None,
               extra: dict[str, Check] | None = None) -> dict[str, Check]:
    """Every check of :func:`fit_check_specs` on ``fit`` of sequence ``key``; ``points`` the depth
    points (T, N, 3) [m, world] and their counts (T,) if the fit loaded them; ``extra`` checks
    computed by the asset itself. ``model`` is the subject's body model."""
    checks = {FINITE: finite_and_bounded(fit, stage), JOINTS: within_joint_limits(fit)}
    finite = checks[FINITE].figures["finite"] == "True"
    if fit.frame == "world":
        pts, counts = points if points is not None else phone_point_clouds(sequence_paths(roots, key)["raw"],
                                                                           CHECK_POINTS)[:2]
        vertices = numpy_forward(model, *(np.nan_to_num(a, nan=1e6) for a in (fit.poses_root, fit.poses_body,
                                                                               fit.trans)), fit.betas)["vertices"]
        checks[DEPTH] = near_depth_points(depth_distances_m(vertices, pts, counts))
    checks |= extra or {}
    checks[STUDIO] = _studio(roots, key, name, fit, model, finite)
    return checks


def check_outputs(name: str, checks: dict[str, Check], accepted: Callable[[str], bool] = lambda _: False
                  ) -> tuple[list[dg.AssetCheckResult], dict]:
    """The check results of asset ``name`` and its metadata entries naming the failed blocking
    checks and those of them ``accepted`` (by check name) as false alarms: an accepted one reports
    its failure with severity WARN, which blocks nothing downstream."""
    results, failed, overridden = [], [], []
    for n, c in checks.items():
        override = not c.passed and n != STUDIO and accepted(n)
        figures = c.figures | ({"accepted": "yes: a person accepted this failure (EMDB_ACCEPT_CHECKS)"}
                               if override else {})
        severity = dg.AssetCheckSeverity.WARN if override or n == STUDIO else dg.AssetCheckSeverity.ERROR
        results.append(dg.AssetCheckResult(asset_key=name, check_name=n, passed=c.passed, metadata=figures,
                                           severity=severity, description=str(c.figures.get("reason", "")) or None))
        if not c.passed and n != STUDIO:
            (overridden if override else failed).append(n)
    return results, {FAILED_KEY: ", ".join(failed) or "none", ACCEPTED_KEY: ", ".join(overridden) or "none"}


def failure_lines(name: str, key: str, checks: dict[str, Check]) -> list[str]:
    """One line per failed blocking check of asset ``name`` for sequence ``key``: the check, its
    reason and the override that would accept it."""
    return [f"{name} {key}: check {n} failed: {c.figures.get('reason', c.figures)} (if this is a false alarm: "
            f"EMDB_ACCEPT_CHECKS={key}:{name}:{n})" for n, c in checks.items() if not c.passed and n != STUDIO]


def silhouette_check(iou_stage2: np.ndarray, iou_stage3: np.ndarray) -> Check:
    """Stage 3's mean mesh-silhouette IoU not below stage 2's by more than the tolerance."""
    s2, s3 = float(np.mean(iou_stage2)), float(np.mean(iou_stage3))
    return Check(s3 >= s2 - SILHOUETTE_TOLERANCE, {"iou_stage2": s2, "iou_stage3": s3})


def recorded_checks(instance: dg.DagsterInstance, asset: dg.AssetKey, partition: str | None
                    ) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The failed blocking checks and the accepted failures that the latest materialisation of
    ``asset`` for ``partition`` (``None``: unpartitioned) names in its metadata (:data:`FAILED_KEY`,
    :data:`ACCEPTED_KEY`); none for an asset this instance has no record of."""
    records = instance.fetch_materializations(dg.AssetRecordsFilter(
        asset_key=asset, asset_partitions=[partition] if partition is not None else None), limit=1).records
    metadata = records[0].asset_materialization.metadata if records else {}

    def named(key: str) -> tuple[str, ...]:
        entry = metadata.get(key)
        return () if entry is None or entry.value == "none" else tuple(c.strip() for c in entry.value.split(","))
    return named(FAILED_KEY), named(ACCEPTED_KEY)


def blocking_failures(instance: dg.DagsterInstance, key: str, fits: list[str]) -> tuple[list[str], list[str]]:
    """The failed blocking checks ("asset: check, check") of the latest materialisation of each
    of ``fits`` for sequence ``key`` (:func:`recorded_checks`), and the accepted failures
    ("asset:check"). Assets this instance has no record of (artefacts made by another instance)
    are not judged: their checks ran there."""
    problems, accepted = [], []
    for name in fits:
        failed, ok = recorded_checks(instance, dg.AssetKey(name), key)
        if failed:
            problems.append(f"{name}: {', '.join(failed)}")
        accepted += [f"{name}:{c}" for c in ok]
    return problems, accepted


def release_gate(instance: dg.DagsterInstance, key: str, fits: list[str]) -> list[str]:
    """Raise :class:`dagster.Failure` when any of ``fits`` for sequence ``key`` failed a blocking
    check (:func:`blocking_failures`); else return the accepted failures ("asset:check")."""
    problems, accepted = blocking_failures(instance, key, fits)
    if problems:
        raise dg.Failure(f"{key} is not released: its fits failed blocking checks ({'; '.join(problems)}); "
                         "see the checks in the UI and rematerialise the fits",
                         metadata={"failed": dg.MetadataValue.json(problems)})
    return accepted


def left_out(instance: dg.DagsterInstance, present: Iterable[str], fits: list[str]) -> dict[str, str]:
    """The registered sequences an aggregate leaves out (those not in ``present``), each with why:
    the blocking checks its ``fits`` failed, or no materialisation (its run failed)."""
    out = {}
    for key in sorted(set(sequence_keys(instance)) - set(present)):
        problems, _ = blocking_failures(instance, key, fits)
        out[key] = (f"its fits failed blocking checks ({'; '.join(problems)})" if problems
                    else "not materialised: its run failed or has not run (see the UI)")
    return out
