"""The GPU pool: with ``EMDB_DEVICE=cuda`` the steps on the device (the fits, stage 3's chunks) are
in the ``gpu`` pool; under the project's instance settings two of its steps never run at once,
whatever the executor would allow; on Dask they run only on a worker that declares the GPU, the
other steps anywhere. The CPU stands in for the GPU."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import dagster as dg
import pytest
from distributed import Client, Nanny, Scheduler, SpecCluster

from emdb_assets.dask_steps import DASK_GPU, dask_steps_executor
from emdb_assets.resources import GPU_POOL, device_pool
from emdb_assets.settings import read_settings

REPO = Path(__file__).resolve().parents[2]
FITS = ["stage1_fit", "stage2_fit", "stage2_fit_no_rec", "stage2_fit_no_prior"]
REFINEMENT_STEPS = {"stage3": "stage3_fit.stage3_chunk", "temporal": "temporal_fit"}
SECONDS = 4.0  # each stand-in step's work: long beside a step process's start, so free steps overlap
STEPS_EACH = 3  # GPU and CPU steps on Dask: placed by chance, all three GPU steps would land on its worker 1 time in 8


def _pools(env: dict[str, str]) -> dict[str, str | None]:
    """The pool of every op of the code location as it loads under ``env``."""
    script = """
import json
from emdb_assets.definitions import defs
graph = defs.resolve_asset_graph()
pools = {}
for key in graph.get_all_asset_keys():
    node = graph.get(key)
    if node.is_materializable:
        a = graph.assets_def_for_key(key)
        for op in a.node_def.iterate_op_defs() if hasattr(a.node_def, "iterate_op_defs") else [a.node_def]:
            name = key.to_user_string() if op.name == a.node_def.name else f"{key.to_user_string()}.{op.name}"
            pools[name] = op.pool
print(json.dumps(pools))
"""
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, env={**os.environ, **env}, capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("refinement", sorted(REFINEMENT_STEPS))
def test_the_device_steps_go_to_the_gpu_pool_on_cuda_only(refinement):
    assert device_pool(read_settings({"EMDB_DEVICE": "cuda"})) == GPU_POOL and device_pool(read_settings({})) is None
    on_gpu = _pools({"EMDB_DEVICE": "cuda", "EMDB_REFINEMENT": refinement})
    assert sorted(name for name, pool in on_gpu.items() if pool == GPU_POOL) == sorted(
        [*FITS, REFINEMENT_STEPS[refinement]])
    assert all(pool is None for pool in _pools({"EMDB_DEVICE": "cpu", "EMDB_REFINEMENT": refinement}).values())


def _stand_in(name: str, pool: str | None, seconds: float = SECONDS) -> dg.OpDefinition:
    """A step that works ``seconds`` and records when, and in which process's child (the Dask worker's)."""
    @dg.op(name=name, pool=pool)
    def step() -> None:
        start = time.time()
        time.sleep(seconds)
        path = Path(os.environ["EMDB_POOL_TEST_DIR"]) / f"{name}.json"
        path.write_text(json.dumps({"start": start, "end": time.time(), "parent": os.getppid()}))

    return step


@dg.job(executor_def=dg.multiprocess_executor.configured({"max_concurrent": 2}))
def pooled():
    for i in range(2):
        _stand_in(f"fit_{i}", GPU_POOL)()


@dg.job(executor_def=dg.multiprocess_executor.configured({"max_concurrent": 2}))
def free():
    for i in range(2):
        _stand_in(f"fit_{i}", None)()


@pytest.mark.parametrize(("job", "overlap"), [("pooled", False), ("free", True)])
def test_two_gpu_steps_never_run_at_once(tmp_path, monkeypatch, job, overlap):
    home = tmp_path / "home"
    home.mkdir()
    shutil.copy(REPO / "dagster_home" / "dagster.yaml", home)  # the project's pool limit
    monkeypatch.setenv("EMDB_POOL_TEST_DIR", str(tmp_path))
    with dg.DagsterInstance.from_config(str(home)) as instance:
        result = dg.execute_job(dg.reconstructable(globals()[job]), instance)
        assert result.success
    a, b = (json.loads((tmp_path / f"fit_{i}.json").read_text()) for i in range(2))
    # the free steps ran side by side: the limit is what kept the pooled ones apart
    assert (a["start"] < b["end"] and b["start"] < a["end"]) is overlap


@dg.job(executor_def=dask_steps_executor)
def on_dask():
    for i in range(STEPS_EACH):
        _stand_in(f"gpu_{i}", GPU_POOL, 0.5)()
        _stand_in(f"cpu_{i}", None, 0.5)()


def test_on_dask_gpu_steps_run_only_on_the_worker_that_declares_the_gpu(tmp_path, monkeypatch):
    home = tmp_path / "home"
    home.mkdir()
    shutil.copy(REPO / "dagster_home" / "dagster.yaml", home)
    monkeypatch.setenv("EMDB_POOL_TEST_DIR", str(tmp_path))
    # the step processes import this module by name, as pytest did: from the tests folder
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(Path(__file__).parent),
                                                                  os.environ.get("PYTHONPATH")])))
    workers = {"cpu": {"cls": Nanny, "options": {"nthreads": 1}},
               "gpu": {"cls": Nanny, "options": {"nthreads": 1, "resources": {DASK_GPU: 1}}}}
    scheduler = {"cls": Scheduler, "options": {"host": "127.0.0.1", "dashboard_address": None}}
    with SpecCluster(workers=workers, scheduler=scheduler) as cluster, Client(cluster) as client:
        pids = client.run(os.getpid)
        gpu_worker = pids[cluster.workers["gpu"].worker_address]
        with dg.DagsterInstance.from_config(str(home)) as instance:
            result = dg.execute_job(dg.reconstructable(on_dask), instance, run_config={
                "execution": {"config": {"address": cluster.scheduler_address}}})
            assert result.success
    ran_on = {p.stem: json.loads(p.read_text())["parent"] for p in tmp_path.glob("*_?.json")}
    assert sorted(ran_on) == sorted(f"{kind}_{i}" for kind in ("cpu", "gpu") for i in range(STEPS_EACH))
    assert {ran_on[f"gpu_{i}"] for i in range(STEPS_EACH)} == {gpu_worker}
    assert set(ran_on.values()) <= set(pids.values())
