import json
import os
import subprocess
import sys
from datetime import UTC, datetime, timedelta
from pathlib import Path

import dagster as dg
import numpy as np
import pytest
from dagster._core.definitions.observe import observe

from emdb_assets.assets.ingest import demo_frame_preview, raw_capture_inventory
from emdb_assets.assets.raw import method_predictions, predictions_version
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.resources import CaptureRoots
from emdb_assets.settings import read_settings
from emdb_core.body.sequence import SmplSequence
from emdb_core.evaluation.predictions import prediction_path, write_prediction

REPO = Path(__file__).resolve().parents[2]


def test_raw_assets_materialise_on_simulated_root(sim, tmp_path):
    roots = CaptureRoots(raw_root=str(sim.out), output_root=str(tmp_path / "out"))
    result = dg.materialize([raw_capture_inventory, demo_frame_preview],
                            resources=pipeline_resources(roots))
    assert result.success
    mats = {m.asset_key.path[-1]: m for m in (e.event_specific_data.materialization
                                               for e in result.get_asset_materialization_events())}
    assert mats["raw_capture_inventory"].metadata["sequences"].value == 2
    rows = json.loads((tmp_path / "out" / "raw_capture_inventory.json").read_text())
    assert [r["n_frames"] for r in rows] == [150, 150] and rows[0]["em_sensors"] == 12
    assert list((tmp_path / "out" / "previews").glob("*.png"))


def test_code_location_levels_versions_and_schedule():
    from emdb_assets.definitions import defs
    from emdb_assets.partitions import sequence_partitions, subject_partitions

    graph = defs.resolve_asset_graph()
    nodes = {k.to_user_string(): graph.get(k) for k in graph.get_all_asset_keys()}
    materialisable = {n: a for n, a in nodes.items() if a.is_materializable}
    assert all(a.code_version for a in materialisable.values())  # code changes mark outputs unsynced
    level = {n: a.partitions_def for n, a in materialisable.items()}
    assert level["em_source_offsets"] is None and level["accuracy_report"] is None and level["emdb_release"] is None
    assert level["subject_shape"] == sequence_partitions == level["stage2_fit"] == level["release_sequence"]
    assert level["phone_pose_accuracy"] == subject_partitions


def test_the_nightly_schedule_runs_until_the_new_predictions_are_scored(tmp_path):
    """Ticks: new predictions before any release (skipped, says why); after the release (a run);
    while that run is in flight (skipped); after it failed (a run again: a failed scoring is
    retried); once both split evaluations scored that folder (skipped, even if another observation
    of the folder came between); a method added (a new run)."""
    from emdb_assets.definitions import defs
    from emdb_assets.jobs import SPLIT_EVALUATIONS
    from emdb_assets.schedules import PREDICTIONS_TAG

    job = defs.resolve_job_def("nightly_reevaluation")
    assert {k.to_user_string() for k in job.asset_layer.selected_asset_keys} == {
        "method_predictions", "baseline_evaluation", "global_evaluation"}
    schedule = defs.resolve_schedule_def("nightly_reevaluation")
    assert schedule.cron_schedule == "0 3 * * *" and schedule.default_status == dg.DefaultScheduleStatus.STOPPED
    roots = CaptureRoots(raw_root=str(tmp_path / "raw"), output_root=str(tmp_path / "out"),
                         predictions_root=str(tmp_path / "predictions"))
    seq = SmplSequence(np.zeros((4, 3)), np.zeros((4, 69)), np.zeros((4, 3)), np.zeros(10), "male", "camera")
    write_prediction(prediction_path(roots.predictions, "mine", "P1", "00_walk"), seq)
    with dg.instance_for_test() as instance:
        def tick():
            with dg.build_schedule_context(instance=instance, resources={"roots": roots}) as context:
                return schedule.evaluate_tick(context)

        def launched(request: dg.RunRequest, status: dg.DagsterRunStatus) -> None:
            run = instance.create_run_for_job(job, tags=request.tags, status=status)
            assert instance.get_run_by_id(run.run_id).tags[PREDICTIONS_TAG] == predictions_version(roots)[:16]

        assert "no release to score them on yet" in tick().skip_message
        instance.report_runless_asset_event(dg.AssetMaterialization("emdb_release"))
        first = tick().run_requests
        assert len(first) == 1
        launched(first[0], dg.DagsterRunStatus.STARTED)
        assert tick().skip_message.endswith("are being scored")
        for run in instance.get_runs():
            instance.report_run_failed(run)
        assert len(tick().run_requests) == 1  # the failed scoring is tried again
        assert observe([method_predictions], instance=instance, resources={"roots": roots}).success
        assert len(tick().run_requests) == 1  # observed is not scored
        for name in SPLIT_EVALUATIONS:
            instance.report_runless_asset_event(dg.AssetMaterialization(
                name, metadata={"predictions": predictions_version(roots)}))
        assert tick().skip_message.endswith("are scored already")
        write_prediction(prediction_path(roots.predictions, "other", "P1", "00_walk"), seq)
        again = tick().run_requests
        assert len(again) == 1 and again[0].tags != first[0].tags


def test_the_observation_schedules_observe_every_partition_in_one_run_each(sim, tmp_path):
    """Each quarter hour, one run per observation job (two in all, whatever the partitions); a
    tick while the previous run is in flight requests none; the run observes every partition."""
    from emdb_assets.definitions import defs
    from emdb_assets.partitions import register

    roots = CaptureRoots(raw_root=str(sim.out), output_root=str(tmp_path / "out"))
    schedules = [s for s in defs.schedules if s.name != "nightly_reevaluation"]
    assert sorted(s.job_name for s in schedules) == ["observe_sources", "observe_subject_sources"]
    with dg.instance_for_test() as instance:
        _, keys = register(instance, sim.out)
        for schedule in schedules:
            assert schedule.cron_schedule == "*/15 * * * *"
            with dg.build_schedule_context(instance=instance) as context:
                requests = schedule.evaluate_tick(context).run_requests
            assert len(requests) == 1 and requests[0].partition_key is None
            job = defs.resolve_job_def(schedule.job_name)
            instance.create_run_for_job(job, status=dg.DagsterRunStatus.STARTED)
            with dg.build_schedule_context(instance=instance) as context:
                assert "still in flight" in schedule.evaluate_tick(context).skip_message
        assert defs.resolve_job_def("observe_sources").execute_in_process(
            instance=instance, resources=pipeline_resources(roots)).success
        records = instance.fetch_observations(dg.AssetKey("raw_sequence"), limit=100).records
        assert sorted(r.partition_key for r in records) == sorted(keys) and len({r.run_id for r in records}) == 1


@pytest.mark.parametrize(("env", "chosen"), [({}, "temporal"), ({"EMDB_DEVICE": "cuda"}, "stage3"),
                                             ({"EMDB_REFINEMENT": "stage3"}, "stage3"),
                                             ({"EMDB_DEVICE": "cuda", "EMDB_REFINEMENT": "temporal"}, "temporal")])
def test_the_refinement_follows_the_device_unless_set(env, chosen):
    assert read_settings(env).refinement == chosen


@pytest.mark.parametrize(("env", "message"), [
    ({"EMDB_REFINEMENT": "stage4"}, r"^EMDB_REFINEMENT='stage4': expected one of \['stage3', 'temporal'\]$"),
    ({"EMDB_FIT_MODE": "quick"}, r"^EMDB_FIT_MODE='quick': expected one of \['fast', 'paper'\]$"),
    ({"EMDB_DEVICE": "gpu"}, r"^EMDB_DEVICE='gpu': expected 'cpu', 'cuda' or 'cuda:N'$"),
    ({"EMDB_STAGE3_EPOCHS": "-3"}, r"^EMDB_STAGE3_EPOCHS='-3': expected a whole number"),
    ({"EMDB_OBSERVATION_CRON": "every 5 min"}, r"^EMDB_OBSERVATION_CRON='every 5 min': expected a cron schedule")])
def test_a_bad_setting_is_refused_in_one_line_naming_it(env, message):
    with pytest.raises(ValueError, match=message):
        read_settings(env)


_VERSIONS = ("from emdb_assets.definitions import defs; g = defs.resolve_asset_graph(); import json; "
             "print(json.dumps({k.to_user_string(): g.get(k).code_version for k in g.get_all_asset_keys() "
             "if g.get(k).is_materializable}))")


def _code_versions(env: dict[str, str]) -> dict[str, str]:
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("EMDB_FIT", "EMDB_DEVICE", "EMDB_REFINE",
                                                                       "EMDB_STAGE3"))}
    out = subprocess.run([sys.executable, "-c", _VERSIONS], env={**clean, **env}, capture_output=True, text=True,
                         check=True).stdout
    return json.loads(out.splitlines()[-1])


@pytest.mark.parametrize(("before", "after", "changed"), [
    ({}, {"EMDB_FIT_MODE": "paper"}, {"stage1_fit", "stage2_fit", "stage2_fit_no_rec", "stage2_fit_no_prior"}),
    ({}, {"EMDB_DEVICE": "cuda", "EMDB_REFINEMENT": "temporal"},
     {"subject_shape", "stage1_fit", "stage2_fit", "stage2_fit_no_rec", "stage2_fit_no_prior", "temporal_fit"}),
    ({"EMDB_REFINEMENT": "stage3"}, {"EMDB_REFINEMENT": "stage3", "EMDB_STAGE3_EPOCHS": "50"}, {"stage3_fit"}),
    ({"EMDB_REFINEMENT": "stage3"}, {"EMDB_REFINEMENT": "stage3", "EMDB_STAGE3_PRESET": "full"}, {"stage3_fit"})])
def test_a_setting_that_changes_outputs_changes_exactly_their_code_versions(before, after, changed):
    """So a switch shows as "code version changed" in the UI and stale to emdb-run, for exactly the
    assets it changes (what follows them is stale upstream); the rest stays up to date."""
    old, new = _code_versions(before), _code_versions(after)
    assert old.keys() == new.keys()
    assert {name for name in old if old[name] != new[name]} == changed


_WIRING = ("from emdb_assets.definitions import defs; import dagster as dg; g = defs.resolve_asset_graph(); "
           "job = defs.get_repository_def().get_job('sequences').asset_layer.executable_asset_keys; "
           "names = lambda keys: sorted({k.to_user_string() for k in keys} & {'emp_fit', 'temporal_fit', "
           "'stage3_fit'}); print(names(g.get_all_asset_keys()), names(g.get(dg.AssetKey('emp_fit')).parent_keys), "
           "names(job))")


@pytest.mark.parametrize(("refinement", "refined"), [("temporal", "temporal_fit"), ("stage3", "stage3_fit")])
def test_only_the_chosen_refinement_is_defined_and_emp_is_made_from_it(refinement, refined):
    """The definitions read the choice when they load: the other refinement is not in them, EMP's
    parent is the chosen one, and the sequence level runs it."""
    env = {**os.environ, "EMDB_REFINEMENT": refinement}
    out = subprocess.run([sys.executable, "-c", _WIRING], env=env, capture_output=True, text=True, check=True).stdout
    last = sorted(["emp_fit", refined])
    assert out.splitlines()[-1] == f"{last} ['{refined}'] {last}"


def test_the_instance_queues_in_process_runs_side_by_side_and_one_gpu_step(tmp_path):
    """The layout emdb-run measured fastest for the UI's and the daemon's runs: a run per core of
    this project's machines, each keeping its steps in its own process; GPU steps one at a time."""
    from emdb_assets.definitions import defs

    (tmp_path / "dagster.yaml").write_text((REPO / "dagster_home" / "dagster.yaml").read_text())
    with dg.DagsterInstance.from_config(str(tmp_path)) as instance:
        assert type(instance.run_coordinator).__name__ == "QueuedRunCoordinator"
        config = instance.get_concurrency_config()
        assert config.run_queue_config.max_concurrent_runs == 2 and config.pool_config.default_pool_limit == 1
    executor = defs.resolve_job_def("sequences").executor_def
    assert executor.config_schema.config_type.fields["in_process"].default_value is True


def test_the_level_jobs_cover_the_graph_once_in_dependency_order():
    from emdb_assets.definitions import defs
    from emdb_assets.jobs import LEVELS

    repo = defs.get_repository_def()
    graph = repo.asset_graph
    level_of = {}
    for i, level in enumerate(LEVELS):
        for key in repo.get_job(level.name).asset_layer.executable_asset_keys:
            assert key not in level_of and graph.get(key).partitions_def == level.partitions
            level_of[key] = i
    assert set(level_of) == {k for k in graph.get_all_asset_keys() if graph.get(k).is_materializable}
    for key, i in level_of.items():  # a level needs only the levels before it (sources: none)
        assert all(level_of.get(parent, -1) <= i for parent in graph.get(key).parent_keys), key
    assert [level.name for level in LEVELS] == ["rig", "subjects", "sequences", "reports", "releases", "dataset"]
    assert {k.to_user_string() for k, i in level_of.items() if i == 3} == {"accuracy_report", "emdb1_split",
                                                                          "emdb2_split"}


def test_automation_follows_the_observed_sources(sim, tmp_path, monkeypatch):
    """A fresh instance with the capture's partitions: the automation requests no observation (the
    schedules observe) and nothing before the sources are observed; once they are, what reads only
    them and what follows in the same run; nothing after an input whose blocking check failed."""
    from emdb_assets.assets import ASSETS, calibration
    from emdb_assets.assets.calibration import em_source_offsets, subject_shape
    from emdb_assets.partitions import register, subject_partitions

    sources = [a for a in ASSETS if isinstance(a, dg.SourceAsset)]
    assert all(a.automation_condition is None for a in sources)
    resources = pipeline_resources(CaptureRoots(raw_root=str(sim.out), output_root=str(tmp_path / "out"),
                                                ground_truth_root=str(sim.gt_out)))
    defs = dg.Definitions(assets=ASSETS, resources=resources)
    start = datetime(2026, 12, 22, 9, 1, tzinfo=UTC)
    with dg.instance_for_test() as instance:
        _, keys = register(instance, sim.out)

        def tick(minutes: float, cursor=None):
            result = dg.evaluate_automation_conditions(defs=defs, instance=instance, cursor=cursor,
                                                       evaluation_time=start + timedelta(minutes=minutes))
            return result, {(k.to_user_string(), p) for k in defs.resolve_asset_graph().get_all_asset_keys()
                            for p in (result.get_requested_partitions(k) if result.get_num_requested(k) else ())}

        first, requested = tick(0)
        observation, requested = tick(16, first.cursor)
        assert requested == set()
        subject_level = [a for a in sources if a.partitions_def == subject_partitions]
        for group in (subject_level, [a for a in sources if a not in subject_level]):  # one partitioning per run
            assert observe(group, instance=instance, resources=resources).success
        followed, requested = tick(17, observation.cursor)
        rig = {(name, None) for name in ("em_source_offsets", "raw_capture_inventory", "demo_frame_preview")}
        per_sequence = {(name, k) for name in ("subject_shape", "synced_streams") for k in keys}
        assert requested == rig | per_sequence | {("phone_pose_accuracy", "P0")}
        # a shape whose blocking check fails (re-materialised from the UI, say) stops there: what
        # follows is requested for the other sequence only
        assert dg.materialize(ASSETS, selection=[em_source_offsets], resources=resources, instance=instance).success
        real = calibration.scan_fit_check
        monkeypatch.setattr(calibration, "scan_fit_check", lambda shape: (False, real(shape)[1]))
        assert not dg.materialize(ASSETS, selection=[subject_shape], partition_key=keys[1], resources=resources,
                                  instance=instance, raise_on_error=False).success
        monkeypatch.undo()
        assert dg.materialize(ASSETS, selection=[subject_shape], partition_key=keys[0], resources=resources,
                              instance=instance).success
        _, requested = tick(18, followed.cursor)
        assert ("skin_to_sensor_offsets", keys[0]) in requested and ("skin_to_sensor_offsets", keys[1]) not in requested


def test_emdb_run_refuses_a_bad_setup_in_one_line(tmp_path, monkeypatch, capsys):
    from emdb_assets import emdb_run

    def refusal(raw: Path, out: Path, *argv: str, accepted: str = "") -> str:
        monkeypatch.setattr(emdb_run, "CaptureRoots", lambda: CaptureRoots(raw_root=str(raw), output_root=str(out),
                                                                           accepted_checks=accepted))
        with pytest.raises(SystemExit) as exit_:
            emdb_run.main(list(argv))
        assert exit_.value.code == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("emdb-run: ")
        return lines[0]

    raw = tmp_path / "raw"
    raw.mkdir()
    monkeypatch.delenv("DAGSTER_HOME", raising=False)
    assert "DAGSTER_HOME is not set" in refusal(raw, tmp_path / "out")
    monkeypatch.setenv("DAGSTER_HOME", str(tmp_path))
    assert f"raw root {tmp_path / 'nowhere'} not found" in refusal(tmp_path / "nowhere", tmp_path / "out")
    assert "its parent folder does not exist" in refusal(raw, tmp_path / "no" / "out")
    assert "unknown level stage9" in refusal(raw, tmp_path / "out", "stage9")
    # a typo in the accepted checks would leave the check blocking while the user believes it accepted
    assert "entry 'stage1_fit' is not ASSET:CHECK" in refusal(raw, tmp_path / "out", accepted="stage1_fit")
    assert "names stage1_fit:within_joint_limit, which is no blocking check" in refusal(
        raw, tmp_path / "out", accepted="subject_shape:fits_scan,stage1_fit:within_joint_limit")
    assert "sequence 'P0_01_jgo', which the raw root does not hold" in refusal(
        raw, tmp_path / "out", accepted="P0_01_jgo:stage1_fit:within_joint_limits")
    monkeypatch.setenv("EMDB_SMPL_DIR", str(tmp_path))  # no SMPL files there
    assert "smpl.is.tue.mpg.de" in refusal(raw, tmp_path / "out")


def test_dg_and_the_workspace_name_one_code_location():
    """``dg dev`` (pyproject's [tool.dg.project]) and ``scripts/ui.sh`` (workspace.yaml) load the
    same location under the same name, so the daemon's sensor and schedule state is one."""
    import tomllib

    import yaml
    from dagster_dg_core.context import DgContext

    repo = Path(__file__).resolve().parents[2]
    workspace = yaml.safe_load((repo / "workspace.yaml").read_text())["load_from"][0]["python_module"]
    dg_context = DgContext.for_project_environment(repo, {})
    project = tomllib.loads((repo / "pyproject.toml").read_text())["tool"]["dg"]["project"]
    assert dg_context.code_location_name == workspace["location_name"] == "emdb_pipeline"
    assert project["code_location_target_module"] == workspace["module_name"]


def test_config_fields_with_fixed_values_are_checked_by_the_launchpad():
    """The launchpad validates the split evaluation's reference and the stage 3 preset against
    their values (Literal types), as ``dg.validate_run_config`` does; the settings name the same
    values."""
    from typing import get_args

    from emdb_assets.assets.evaluation import SplitEvaluationConfig
    from emdb_assets.definitions import defs
    from emdb_assets.resources import Stage3Resource
    from emdb_assets.settings import STAGE3_PRESETS
    from emdb_core.fitting.stage3.config import PRESETS

    assert set(get_args(Stage3Resource.model_fields["preset"].annotation)) == {"", *PRESETS} == {"", *STAGE3_PRESETS}
    assert set(get_args(SplitEvaluationConfig.model_fields["reference"].annotation)) == {"release", "ground_truth"}
    job = defs.resolve_job_def("dataset")
    assert dg.validate_run_config(job, {"ops": {"baseline_evaluation": {"config": {"reference": "ground_truth"}}}})
    with pytest.raises(dg.DagsterInvalidConfigError, match="not in enum type"):
        dg.validate_run_config(job, {"ops": {"baseline_evaluation": {"config": {"reference": "studio"}}}})


def test_a_missing_raw_folder_is_that_partitions_to_report(tmp_path):
    """A registered sequence whose raw folder is gone is observed as "missing"; the other sequences
    are observed as ever (one missing folder failed every observation)."""
    from emdb_assets.assets.raw import MISSING, raw_sequence
    from emdb_assets.partitions import sequence_partitions

    raw = tmp_path / "raw"
    (raw / "P0" / "00_here").mkdir(parents=True)
    (raw / "P0" / "00_here" / "em.parquet").write_bytes(b"1")
    instance = dg.DagsterInstance.ephemeral()
    instance.add_dynamic_partitions(sequence_partitions.name, ["P0_00_here", "P0_01_gone"])
    roots = CaptureRoots(raw_root=str(raw), output_root=str(tmp_path / "out"))
    result = observe([raw_sequence], instance=instance, resources={"roots": roots})
    assert result.success
    versions = {e.partition: e.event_specific_data.asset_observation.tags["dagster/data_version"]
                for e in result.get_asset_observation_events()}
    assert versions["P0_01_gone"] == MISSING and versions["P0_00_here"] == roots.fingerprint(raw / "P0" / "00_here")
