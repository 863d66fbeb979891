"""Reprocessing one subject recomputes only what depends on it, by Dagster's own data versions and
stale status. Dagster calls an asset stale when a direct input's data version (or its own code
version) changed; materialising stale assets wave after wave, as eager automation does, must rerun
exactly the changed subject's downstream partitions and the aggregate, and a code-version change
exactly the asset's partitions and everything downstream."""

from __future__ import annotations

import json
import warnings

import dagster as dg
import numpy as np
import pytest
from dagster._core.definitions.data_version import StaleStatus
from dagster._core.definitions.observe import observe
from dagster._core.storage.asset_check_execution_record import AssetCheckExecutionRecordStatus
from dagster._utils.test.data_versions import get_stale_status_resolver
from helpers import run_sim

from emdb_assets.assets.calibration import em_source_offsets, skin_to_sensor_offsets, subject_shape
from emdb_assets.assets.evaluation import accuracy_report, sequence_evaluation
from emdb_assets.assets.fitting import stages
from emdb_assets.assets.fitting.refinement import REFINEMENT_ASSETS, temporal_fit
from emdb_assets.assets.fitting.stages import FIT_ASSETS, stage2_fits, stage2_smoothed
from emdb_assets.assets.raw import (
    body_model_files,
    raw_ground_truth,
    raw_rig_recording,
    raw_sequence,
    raw_subject_studio,
)
from emdb_assets.assets.release import RELEASE_CHAIN
from emdb_assets.assets.sync import synced_streams
from emdb_assets.definitions import defs
from emdb_assets.fit_checks import release_gate
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.jobs import LEVELS
from emdb_assets.partitions import register
from emdb_assets.planning import Blocked, level_runs, outdated_assets
from emdb_assets.resources import BodyModelResource, CaptureRoots
from emdb_core.body.model import procedural_model_path
from emdb_core.body.model_files import load_model_dict, write_model_pkl
from emdb_core.body.sequence import SmplSequence

pytestmark = pytest.mark.filterwarnings("ignore:Property `OpDefinition.version` is deprecated:DeprecationWarning")

SOURCES = [body_model_files, raw_rig_recording, raw_subject_studio, raw_sequence, raw_ground_truth]
PER_SEQUENCE = [
    subject_shape,
    skin_to_sensor_offsets,
    synced_streams,
    *FIT_ASSETS,
    *REFINEMENT_ASSETS,
    sequence_evaluation,
]


def _name(a) -> str:
    return a.key.to_user_string()


@pytest.fixture(scope="module")
def lineage(tmp_path_factory):
    """Two subjects with one short sequence each, the whole chain materialised once."""
    warnings.filterwarnings("ignore", category=dg.BetaWarning)
    root = tmp_path_factory.mktemp("lineage")
    sim = run_sim(root, subjects=2, sequences=1, seconds=2.0)
    instance = dg.DagsterInstance.ephemeral()
    _, keys = register(instance, sim.out)
    resources = pipeline_resources(CaptureRoots(raw_root=str(sim.out), output_root=str(root / "out"),
                                                ground_truth_root=str(sim.gt_out)), BodyModelResource(torch_threads=2))
    assets = [*SOURCES, em_source_offsets, *PER_SEQUENCE, accuracy_report]
    assert observe(SOURCES, instance=instance, resources=resources).success
    assert dg.materialize(assets, selection=[em_source_offsets], resources=resources, instance=instance).success
    for key in keys:
        assert dg.materialize(assets, selection=PER_SEQUENCE, partition_key=key, resources=resources,
                              instance=instance).success
    assert dg.materialize(assets, selection=[accuracy_report], resources=resources, instance=instance).success
    return sim, instance, resources, assets, keys


def _stale(instance, assets, keys) -> set[tuple[str, str | None]]:
    resolver = get_stale_status_resolver(instance, assets)
    out = set()
    for a in assets:
        if a in SOURCES:
            continue
        for part in (keys if a.partitions_def else [None]):
            status = resolver.get_status(a.key, part)
            assert status != StaleStatus.MISSING, (a.key, part)
            if status == StaleStatus.STALE:
                out.add((_name(a), part))
    return out


def _rerun_until_fresh(instance, resources, assets, keys) -> tuple[list[set], set]:
    """Materialise what Dagster calls stale, wave after wave, until nothing is; the waves of stale
    (asset, partition) pairs and every pair materialised."""
    waves, rerun = [], set()
    while stale := _stale(instance, assets, keys):
        waves.append(stale)
        for part in sorted({p for _, p in stale}, key=str):
            selection = [a for a in assets if (_name(a), part) in stale]
            result = dg.materialize(assets, selection=selection, partition_key=part, resources=resources,
                                    instance=instance)
            assert result.success
            rerun |= {(e.asset_key.to_user_string(), e.partition) for e in result.get_asset_materialization_events()}
        assert len(waves) < 12
    return waves, rerun


def test_one_subjects_change_stales_exactly_its_partitions_and_reruns_only_them(lineage):
    sim, instance, resources, assets, keys = lineage
    assert keys == ["P0_00_arm_rotations", "P1_00_leg_raises"]
    assert _stale(instance, assets, keys) == set()
    defs = dg.Definitions(assets=assets, resources=resources)
    before = dg.evaluate_automation_conditions(defs=defs, instance=instance)
    assert before.total_requested == 0  # everything is up to date
    subject_json = sim.out / "P0" / "subject.json"
    doc = json.loads(subject_json.read_text())
    subject_json.write_text(json.dumps({**doc, "note": "re-registered"}))  # one subject's raw files change
    assert observe(SOURCES, instance=instance, resources=resources).success
    p0 = keys[0]
    tick = dg.evaluate_automation_conditions(defs=defs, instance=instance, cursor=before.cursor)
    requested = {(_name(a), p) for a in assets if a not in SOURCES
                 for p in tick.get_requested_partitions(a.key)}
    expected = {(_name(a), p0) for a in PER_SEQUENCE if a is not synced_streams} | {("accuracy_report", None)}
    # eager automation asks for P0's whole chain in one tick; the aggregate, which cannot share a run
    # with one partition, follows on a later tick once P0's evaluation has landed
    assert requested == expected - {("accuracy_report", None)}
    waves, rerun = _rerun_until_fresh(instance, resources, assets, keys)
    assert waves[0] == {("subject_shape", p0), ("skin_to_sensor_offsets", p0)}  # what reads the changed files
    assert rerun == expected  # P0's chain and the aggregate; nothing of P1, nor the rig, nor P0's sync


def test_a_code_version_change_stales_the_asset_and_everything_downstream(lineage):
    _, instance, resources, assets, keys = lineage
    bumped = stage2_smoothed.map_asset_specs(lambda s: s.replace_attributes(code_version=f"{s.code_version}+1"))
    changed = [bumped if a is stage2_smoothed else a for a in assets]
    # the automation sensor's view: nothing to do before the bump; after it, every partition of the
    # asset with what follows it in the same partition (the aggregate on a later tick, as above)
    before = dg.evaluate_automation_conditions(defs=dg.Definitions(assets=assets, resources=resources),
                                               instance=instance)
    assert before.total_requested == 0
    tick = dg.evaluate_automation_conditions(defs=dg.Definitions(assets=changed, resources=resources),
                                             instance=instance, cursor=before.cursor)
    requested = {(_name(a), p) for a in changed if a not in SOURCES and tick.get_num_requested(a.key)
                 for p in tick.get_requested_partitions(a.key)}
    assert requested == {(n, k) for n in ("stage2_smoothed", "sequence_evaluation") for k in keys}
    waves, rerun = _rerun_until_fresh(instance, resources, changed, keys)
    assert waves[0] == {("stage2_smoothed", k) for k in keys}
    assert rerun == ({(n, k) for n in ("stage2_smoothed", "sequence_evaluation") for k in keys}
                     | {("accuracy_report", None)})


def test_a_fit_mode_switch_stales_the_fits_and_what_follows_them(lineage):
    """``EMDB_FIT_MODE`` is in the fits' code versions: the definitions with the paper's solvers
    make stages 1 and 2 stale to the UI's resolver, and emdb-run's plan of a sequence everything
    after them; the calibration and the sync stay up to date."""
    _, instance, resources, assets, keys = lineage
    _rerun_until_fresh(instance, resources, assets, keys)  # the code-version test above left its bump behind
    paper = {"stage1_fit": stages.stage1_asset("paper"),
             **{_name(a): stages.stage2_asset(v, "paper") for a, v in zip(stage2_fits, ("full", "no_rec", "no_prior"))}}
    switched = [paper.get(_name(a), a) for a in assets]
    fits = list(paper)
    assert _stale(instance, switched, keys) == {(n, k) for n in fits for k in keys}
    graph = dg.Definitions(assets=switched, resources=resources).resolve_asset_graph()
    planned = [k.to_user_string() for k in outdated_assets(instance, graph, [a.key for a in PER_SEQUENCE], keys[0])]
    assert planned == [_name(a) for a in PER_SEQUENCE if a not in (subject_shape, skin_to_sensor_offsets,
                                                                  synced_streams)]


def test_switching_the_body_model_stales_exactly_what_poses_a_body(lineage, tmp_path):
    _, instance, resources, assets, keys = lineage
    _rerun_until_fresh(instance, resources, assets, keys)  # the code-version test above left its bump behind
    smpl = tmp_path / "smpl"
    for gender in ("male", "female"):  # the subjects' genders; as some SMPL releases, no neutral model
        data = load_model_dict(procedural_model_path(gender))
        write_model_pkl(smpl / f"SMPL_{gender.upper()}.pkl", {**data, "v_template": 1.02 * data["v_template"]})
    switched = {**resources, "body_model": BodyModelResource(smpl_dir=str(smpl), torch_threads=2)}
    assert observe(SOURCES, instance=instance, resources=switched).success
    waves, rerun = _rerun_until_fresh(instance, switched, assets, keys)
    refinement = [a for a in REFINEMENT_ASSETS if a is temporal_fit]  # poses the body, as stage 2 does
    posing = [subject_shape, skin_to_sensor_offsets, stages.stage1_fit, *stage2_fits, *refinement, sequence_evaluation]
    assert waves[0] == {(_name(a), k) for a in posing for k in keys}  # what reads the body model itself
    assert rerun == ({(_name(a), k) for a in PER_SEQUENCE if a is not synced_streams for k in keys}
                     | {("accuracy_report", None)})  # and what follows them; not the sync, not the rig
    assert _latest(instance, "emp_fit", keys[1])["body_model"].value.startswith("smpl SMPL_FEMALE.pkl (sha256 ")
    assert _latest(instance, "accuracy_report")["body_model"].value.endswith(f"(SMPL files in {smpl})")


def _latest(instance, name: str, key: str | None = None):
    records = instance.fetch_materializations(dg.AssetRecordsFilter(
        asset_key=dg.AssetKey(name), asset_partitions=[key] if key else None), limit=1).records
    return records[0].asset_materialization.metadata


def test_a_diverged_fit_fails_its_checks_blocks_its_run_and_the_release(lineage, monkeypatch):
    """Runs last: it leaves a diverged stage 2 behind in the module's instance."""
    _, instance, resources, assets, keys = lineage

    def diverged(
        sensors, inputs, stage1, cfg, log
    ) -> SmplSequence:  # flies off at 30 m/s, its energy far out of bounds
        T = stage1.n_frames
        return SmplSequence(
            stage1.poses_root,
            stage1.poses_body,
            stage1.trans + np.outer(np.arange(T), [0.0, 0.0, 1.0]),
            stage1.betas,
            stage1.gender,
            "world",
            {"pcl": np.full(T, 50.0)},
            {"seconds": 0.0},
        )

    monkeypatch.setattr(stages, "fit_stage2", diverged)
    key = keys[1]
    result = dg.materialize(
        assets,
        selection=[stage2_fits[0], stage2_smoothed, *REFINEMENT_ASSETS, sequence_evaluation],
        partition_key=key,
        resources=resources,
        instance=instance,
        raise_on_error=False,
    )
    assert not result.success
    checks = {e.check_name: e.passed for e in result.get_asset_check_evaluations() if e.asset_key == stage2_fits[0].key}
    assert checks.pop("studio_accuracy") in (True, False)  # evaluated, not blocking (the pose is stage 1's)
    assert checks == {"finite_and_bounded": False, "within_joint_limits": True, "near_depth_points": False}
    assert [e.asset_key.to_user_string() for e in result.get_asset_materialization_events()] == ["stage2_fit"]
    with pytest.raises(dg.Failure, match=f"{key} is not released.*stage2_fit: finite_and_bounded, near_depth_points"):
        release_gate(instance, key, RELEASE_CHAIN)
    release_gate(instance, keys[0], RELEASE_CHAIN)  # the other sequence's fits passed theirs
    # The failure holds beyond its run: the next plan leaves what follows the fit out for this
    # sequence alone, and says why; accepted, the fit runs again (its check then records the
    # acceptance the release reads) with everything after it.
    sequences = next(level for level in LEVELS if level.name == "sequences")
    repo = defs.get_repository_def()
    runs, blocked = level_runs(instance, repo, sequences)
    assert blocked == [Blocked(key, "stage2_fit", ("finite_and_bounded", "near_depth_points"), key)]
    assert "EMDB_ACCEPT_CHECKS=" + f"{key}:stage2_fit:finite_and_bounded,{key}:stage2_fit:near_depth_points" in str(
        blocked[0])
    planned = {run.partition: set(run.assets) for run in runs}
    after = {"stage2_fit", "stage2_smoothed", "temporal_fit", "emp_fit", "sequence_evaluation"}
    assert not planned.get(key, set()) & after
    runs, blocked = level_runs(instance, repo, sequences, accepts=lambda p, a, c: (p, a) == (key, "stage2_fit"))
    assert blocked == [] and after <= {a for run in runs if run.partition == key for a in run.assets}
    # the instance holds each partition's own check status, as the UI shows it
    history = instance.event_log_storage.get_asset_check_execution_history(
        dg.AssetCheckKey(stage2_fits[0].key, "finite_and_bounded"), limit=20)
    latest = {}
    for record in history:  # newest first
        latest.setdefault(record.partition, record.status)
    assert latest == {key: AssetCheckExecutionRecordStatus.FAILED, keys[0]: AssetCheckExecutionRecordStatus.SUCCEEDED}
    # A person judges the failures false alarms: accepted, they report as warnings, block nothing,
    # and the materialisation and the release gate name them.
    entries = (f"{key}:stage2_fit:finite_and_bounded,stage2_fit:near_depth_points,"  # this sequence's
               "stage2_smoothed:finite_and_bounded,stage2_smoothed:near_depth_points")  # every sequence's
    roots = resources["roots"]
    accepting = {**resources, "roots": CaptureRoots(raw_root=roots.raw_root, output_root=roots.output_root,
                                                    ground_truth_root=roots.ground_truth_root,
                                                    predictions_root=roots.predictions_root, accepted_checks=entries)}
    result = dg.materialize(assets, selection=[stage2_fits[0], stage2_smoothed], partition_key=key,
                            resources=accepting, instance=instance, raise_on_error=False)
    assert result.success
    evaluations = {e.check_name: e for e in result.get_asset_check_evaluations() if e.asset_key == stage2_fits[0].key}
    assert not evaluations["finite_and_bounded"].passed
    assert evaluations["finite_and_bounded"].severity == dg.AssetCheckSeverity.WARN
    assert "frames have an energy above" in evaluations["finite_and_bounded"].metadata["reason"].value
    assert _latest(instance, "stage2_fit", key)["accepted_checks"].value == "finite_and_bounded, near_depth_points"
    assert {e.asset_key.to_user_string() for e in result.get_asset_materialization_events()} == {
        "stage2_fit", "stage2_smoothed"}
    assert release_gate(instance, key, ["stage1_fit", "stage2_fit"]) == [
        "stage2_fit:finite_and_bounded", "stage2_fit:near_depth_points"]
