import json
from pathlib import Path

import dagster as dg

from emdb_assets.io_managers import pipeline_resources
from emdb_assets.assets.raw import demo_frame_preview, raw_capture_inventory
from emdb_assets.resources import CaptureRoots

REPO = Path(__file__).resolve().parents[1]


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
    job = defs.resolve_job_def("nightly_reevaluation")
    assert {k.to_user_string() for k in job.asset_layer.selected_asset_keys} == {
        "accuracy_report", "baseline_evaluation", "global_evaluation", "dataset_statistics"}
    schedule = defs.resolve_schedule_def("nightly_reevaluation")
    assert schedule.cron_schedule == "0 3 * * *" and schedule.default_status == dg.DefaultScheduleStatus.STOPPED
    with dg.build_schedule_context() as context:
        assert len(schedule.evaluate_tick(context).run_requests) == 1


def test_the_instance_queues_runs_one_at_a_time(tmp_path):
    """Eager automation and the UI cannot start runs beside each other on a laptop."""
    (tmp_path / "dagster.yaml").write_text((REPO / "dagster_home" / "dagster.yaml").read_text())
    with dg.DagsterInstance.from_config(str(tmp_path)) as instance:
        assert type(instance.run_coordinator).__name__ == "QueuedRunCoordinator"
        assert instance.get_concurrency_config().run_queue_config.max_concurrent_runs == 1
