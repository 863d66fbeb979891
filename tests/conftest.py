"""Shared fixtures (the helpers the modules share are in ``helpers.py``): one small simulated
capture (paper noise) and its calibration, sync and fits, then the refinement and EMP, the
evaluations and the release, each materialised once for the whole session.

The tests are in tiers, a folder each, by what they need; each test is marked with its folder's
tier (``pytest -m unit``):

- ``unit/``: no simulated capture (analytic cases, small arrays, files written by the test);
  ``bash scripts/test.sh quick`` runs these;
- ``pipeline/``: a simulated capture (the shared one below, or their own) through the core or the
  assets;
- ``system/``: processes beside the test: ``emdb-run`` end to end, the web UI, PostgreSQL, a Dask
  cluster, the benchmarks' smoke runs."""

from __future__ import annotations

import sys
from pathlib import Path

import dagster as dg
import pytest
from helpers import KEYS, MOVING, STUDIO, run_sim

from emdb_assets.assets.calibration import em_source_offsets, skin_to_sensor_offsets, subject_shape
from emdb_assets.assets.evaluation import (
    accuracy_report,
    baseline_evaluation,
    global_evaluation,
    phone_pose_accuracy,
    sequence_evaluation,
)
from emdb_assets.assets.fitting.refinement import REFINEMENT_ASSETS
from emdb_assets.assets.fitting.stages import FIT_ASSETS, stage1_fit, stage2_fits, stage2_smoothed
from emdb_assets.assets.release import dataset_statistics, emdb_release, emdb_splits, release_sequence
from emdb_assets.assets.sync import synced_streams
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.partitions import register
from emdb_assets.resources import BodyModelResource, CaptureRoots
from emdb_core.synthetic.simulate import SimConfig

# a benchmark script imports its helpers as ``support``, from its own folder (on the path when it runs)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
TIERS = ("unit", "pipeline", "system")
CAPTURE_FIXTURES = {"sim", "fitted", "pipeline"}  # what the unit tier must not ask for


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark each test with its folder's tier; a unit test that asks for the shared capture is an error."""
    root = Path(__file__).resolve().parent
    for item in items:
        tier = item.path.resolve().relative_to(root).parts[0]
        if tier not in TIERS:
            raise pytest.UsageError(f"{item.nodeid}: a test module belongs in one of tests/{{{','.join(TIERS)}}}/")
        if tier == "unit" and CAPTURE_FIXTURES & set(item.fixturenames):
            raise pytest.UsageError(f"{item.nodeid}: asks for the simulated capture; it belongs in tests/pipeline/")
        item.add_marker(getattr(pytest.mark, tier))


@pytest.fixture(scope="session")
def sim(tmp_path_factory) -> SimConfig:
    return run_sim(tmp_path_factory.mktemp("sim"))


@pytest.fixture(scope="session")
def fitted(sim, tmp_path_factory):
    """Calibration, sync and all fitting assets of both sequences materialised; the output root."""
    out = tmp_path_factory.mktemp("fit_outputs")
    instance = dg.DagsterInstance.ephemeral()
    register(instance, sim.out)
    resources = pipeline_resources(CaptureRoots(raw_root=str(sim.out), output_root=str(out),
                                                ground_truth_root=str(sim.gt_out)), BodyModelResource(torch_threads=2))
    assets = [em_source_offsets, subject_shape, skin_to_sensor_offsets, synced_streams, stage1_fit, *stage2_fits,
              stage2_smoothed]
    assert dg.materialize(assets, selection=[em_source_offsets], resources=resources, instance=instance).success
    events = {}
    for seq in (STUDIO, MOVING):
        result = dg.materialize(assets, selection=[subject_shape, skin_to_sensor_offsets, synced_streams, stage1_fit,
                                                   *stage2_fits, stage2_smoothed],
                                partition_key=f"P0_{seq}", resources=resources, instance=instance)
        assert result.success
        events[seq] = {e.asset_key.to_user_string(): e.event_specific_data.materialization.metadata
                       for e in result.get_asset_materialization_events()}
        events[seq, "checks"] = {
            (e.asset_key.to_user_string(), e.check_name): e for e in result.get_asset_check_evaluations()
        }
    return out, events


ASSETS = [em_source_offsets, subject_shape, skin_to_sensor_offsets, synced_streams, *FIT_ASSETS,  # fitted upstream
          *REFINEMENT_ASSETS, sequence_evaluation, accuracy_report, baseline_evaluation, global_evaluation,
          phone_pose_accuracy, emdb_splits, release_sequence, emdb_release, dataset_statistics]
SPLITS_CONFIG = {"ops": {"emdb_splits": {"config": {"min_root_path_m": 2.0}}}}  # 5 s clips travel less than 5 m


@pytest.fixture(scope="session")
def pipeline(sim, fitted, tmp_path_factory):
    """The default refinement (the temporal one on the CPU) and EMP, per-sequence evaluation, splits
    and release, and the aggregates; (roots, instance, events). Stage 3 is test_stage3.py's."""
    out, _ = fitted
    roots = CaptureRoots(raw_root=str(sim.out), output_root=str(out), ground_truth_root=str(sim.gt_out),
                         predictions_root=str(tmp_path_factory.mktemp("predictions")))
    resources = pipeline_resources(roots, BodyModelResource(torch_threads=2))
    instance = dg.DagsterInstance.ephemeral()
    register(instance, sim.out)
    events = {}

    def run(selection, partition_key=None, run_config=None):
        result = dg.materialize(ASSETS, selection=selection, partition_key=partition_key, resources=resources,
                                instance=instance, run_config=run_config)
        assert result.success
        for e in result.get_asset_materialization_events():
            events[e.asset_key.to_user_string(), partition_key] = e.event_specific_data.materialization.metadata
        return result

    for key in KEYS:
        run([*REFINEMENT_ASSETS, sequence_evaluation], key)
    run([accuracy_report, emdb_splits], run_config=SPLITS_CONFIG)
    for key in KEYS:
        run([release_sequence], key)
    run([emdb_release, dataset_statistics])
    return roots, run, events
