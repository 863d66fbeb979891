"""A Dagster executor that runs every step as its own ``dagster api execute_step`` process on a
Dask cluster (``distributed``).

Dagster's step-delegating executor (the machinery of its Docker and Kubernetes executors) plans
the run and watches the instance's event log; this step handler only places each step's command
on a Dask worker and reports the worker's exit status. The step process loads the code location,
reads its inputs through the IO managers and writes its events to the instance, so workers need
this project installed, the same raw and output roots, and the run's instance (``DAGSTER_HOME``;
PostgreSQL when workers are on other machines).

``dagster-dask``'s own executor is not used: with Dagster 1.13 and any current ``distributed`` it
fails before the first step, because ``Client.submit`` walks its tuple arguments and Dagster's
records (named tuples) forbid iteration. Here the only argument is the step's command line.

A step of the ``gpu`` pool (:func:`emdb_assets.resources.device_pool`) asks Dask for the worker
resource :data:`DASK_GPU`, so it runs only on a worker started with it
(``dask worker tcp://host:8786 --resources GPU=1``); every other step runs on any worker. The
local cluster's workers share this machine's GPU, so they all declare it when the device is cuda;
the pool's limit keeps the GPU steps one at a time.
"""

import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import dagster as dg
from distributed import Client, Future, LocalCluster, wait

from emdb_assets.dagster_internals import (
    CheckStepHealthResult,
    DagsterEvent,
    EngineEventData,
    RetryMode,
    StepDelegatingExecutor,
    StepHandler,
    StepHandlerContext,
)
from emdb_assets.resources import DEVICE_POOL, GPU_POOL

DASK_GPU = "GPU"  # the Dask worker resource a GPU step needs, one unit per step


def run_step_command(command: list[str]) -> tuple[int, str]:
    """Run one step's command on the worker: (exit code, the end of its stderr). A bare
    ``dagster`` entry point runs with the worker's own Python (``python -m dagster``), so workers
    need no activated environment."""
    if command[0] == "dagster":
        command = [sys.executable, "-m", "dagster", *command[1:]]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    return done.returncode, done.stderr[-4000:]


class DaskStepHandler(StepHandler):
    """Submits each step's command to a Dask scheduler: the one at ``address``, or a
    ``LocalCluster`` on loopback with ``n_workers`` single-threaded worker processes."""

    def __init__(self, address: str | None, n_workers: int) -> None:
        self._address, self._n_workers = address, n_workers
        self._client: Client | None = None
        self._futures: dict[str, Future] = {}

    @property
    def name(self) -> str:
        return "DaskStepHandler"

    @contextmanager
    def connected(self) -> Iterator[None]:
        """Connect (starting the local cluster if no address is given) for one run."""
        cluster = None
        if self._address is None:
            cluster = LocalCluster(n_workers=self._n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=None, resources={DASK_GPU: 1} if DEVICE_POOL else None)
        try:
            with Client(self._address or cluster) as client:
                self._client = client
                try:
                    yield
                finally:  # the step processes report success before they exit: let them exit
                    wait(list(self._futures.values()), timeout=60)
                    self._futures.clear()
        finally:
            self._client = None
            if cluster is not None:
                cluster.close()

    @staticmethod
    def _step_key(context: StepHandlerContext) -> str:
        keys = context.execute_step_args.step_keys_to_execute
        assert keys is not None and len(keys) == 1, f"one step per launch, got {keys}"
        return keys[0]

    def launch_step(self, context: StepHandlerContext) -> Iterator[DagsterEvent]:
        step_key = self._step_key(context)
        command = list(context.execute_step_args.get_command_args())
        gpu = context.get_step_context(step_key).step.pool == GPU_POOL
        future = self._client.submit(run_step_command, command, key=f"{context.execute_step_args.run_id}-{step_key}",
                                     pure=False, resources={DASK_GPU: 1} if gpu else None)
        self._futures[step_key] = future
        yield DagsterEvent.step_worker_starting(
            context.get_step_context(step_key), f"Submitted step {step_key} to the Dask scheduler "
            f"{self._client.scheduler.address}.", metadata={"dask_task": future.key})

    def check_step_health(self, context: StepHandlerContext) -> CheckStepHealthResult:
        future = self._futures.get(self._step_key(context))
        if future is None or not future.done():
            return CheckStepHealthResult.healthy()
        if future.status != "finished":
            return CheckStepHealthResult.unhealthy(f"Dask task {future.key} {future.status}: {future.exception()}")
        code, stderr = future.result()
        if code != 0:
            return CheckStepHealthResult.unhealthy(f"step process exited with {code}: {stderr}")
        return CheckStepHealthResult.healthy()

    def terminate_step(self, context: StepHandlerContext) -> Iterator[DagsterEvent]:
        step_key = self._step_key(context)
        future = self._futures.pop(step_key, None)
        if future is not None:
            future.cancel()
        yield DagsterEvent.engine_event(context.get_step_context(step_key),
                                        f"Cancelled the Dask task of step {step_key}.", EngineEventData())


class DaskStepExecutor(StepDelegatingExecutor):
    """The step-delegating executor, holding the Dask connection for the whole run."""

    def __init__(self, handler: DaskStepHandler, max_concurrent: int | None) -> None:
        super().__init__(handler, retries=RetryMode.DISABLED, max_concurrent=max_concurrent, sleep_seconds=0.2)
        self._handler = handler

    def execute(self, plan_context, execution_plan) -> Iterator[DagsterEvent]:
        with self._handler.connected():
            yield from super().execute(plan_context, execution_plan)


@dg.executor(name="dask_steps", requirements=dg.multiple_process_executor_requirements(), config_schema={
    "address": dg.Field(dg.StringSource, is_required=False,
                        description="Dask scheduler address (tcp://host:8786); default: a LocalCluster per run."),
    "n_workers": dg.Field(int, default_value=2, description="Worker processes of the LocalCluster."),
    "max_concurrent": dg.Field(int, default_value=0, description="Steps in flight at once (0: no limit)."),
})
def dask_steps_executor(init_context: dg.InitExecutorContext) -> DaskStepExecutor:
    """Each step as a ``dagster api execute_step`` process on a Dask worker."""
    config = init_context.executor_config
    handler = DaskStepHandler(config.get("address"), config["n_workers"])
    return DaskStepExecutor(handler, config["max_concurrent"] or None)
