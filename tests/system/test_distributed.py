"""The command line end to end (``emdb-run``, sqlite): a run killed mid-chain (``dg launch``, the
steps in the run's process, the default), resumed by Dagster's state with only what is missing (in-process), then
nothing left to do; and the same capture on the Dask executor with the instance on a real
PostgreSQL server writes byte-identical artefacts (the H.264 release video, whose bytes x264 does not keep under varying
load, decodes to the same pictures)."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import av
import dagster as dg
import numpy as np
import pytest
from helpers import missing_assets, run_sim
from postgres_server import postgres_server

from emdb_core.io.artefacts import read_arrays

REPO = Path(__file__).resolve().parents[2]
VENV = REPO / ".venv" / "bin"
OBSERVATIONS = ("observe_sources", "observe_subject_sources")  # in the run's own process: hashing files
KEY = "P0_00_arm_rotations"
CHAIN = ["subject_shape", "skin_to_sensor_offsets", "synced_streams", "stage1_fit", "stage2_fit", "stage2_fit_no_rec",
         "stage2_fit_no_prior", "stage2_smoothed", "temporal_fit", "emp_fit", "sequence_evaluation"]


def cli_env(sim, out: Path, home: Path, instance_yaml: Path, **env: str) -> dict[str, str]:
    """The environment of a command on the instance at ``home`` (created from ``instance_yaml``)."""
    home.mkdir(parents=True, exist_ok=True)
    shutil.copy(instance_yaml, home / "dagster.yaml")
    return {**os.environ, "DAGSTER_HOME": str(home), "EMDB_RAW_ROOT": str(sim.out), "EMDB_OUTPUT_ROOT": str(out),
            "EMDB_GT_ROOT": str(sim.gt_out), "EMDB_PREDICTIONS_ROOT": str(out / "no_predictions"),
            **env}


def emdb_run(env: dict[str, str], *levels: str) -> str:
    """Run ``emdb-run``; its standard output."""
    result = subprocess.run([VENV / "emdb-run", *levels], cwd=REPO, env=env, capture_output=True, text=True,
                            timeout=1200)
    assert result.returncode == 0, result.stderr[-4000:]
    return result.stdout


def kill_the_chain_after_stage1(env: dict[str, str], home: Path) -> list[str]:
    """Launch the ``sequences`` job as a user would (``dg launch``) and SIGKILL it once stage 1 is
    recorded, while stage 2 runs; the chain's assets that got materialised."""
    subprocess.run([VENV / "emdb-register-partitions"], env=env, check=True, capture_output=True)
    for job in ("observe_sources", "rig"):
        subprocess.run([VENV / "dg", "launch", "--job", job], env=env, cwd=REPO, check=True, capture_output=True)
    run = subprocess.Popen([VENV / "dg", "launch", "--job", "sequences", "--partition", KEY], env=env, cwd=REPO,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    with dg.DagsterInstance.from_config(str(home)) as instance:
        deadline = time.monotonic() + 600
        while missing_assets(instance, ["stage1_fit"], KEY):
            assert run.poll() is None and time.monotonic() < deadline, "the run ended before stage 1"
            time.sleep(0.5)
        os.killpg(run.pid, signal.SIGKILL)
        run.wait()
        pending = missing_assets(instance, CHAIN, KEY)
    return [a for a in CHAIN if a not in pending]


def decoded(path: Path) -> np.ndarray:
    """The RGB frames (T, H, W, 3) of a video."""
    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def file_hashes(root: Path) -> dict[str, str]:
    """SHA-256 of every file under ``root`` except lock files and the temporaries of killed writes."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.endswith((".lock", ".tmp"))}


@pytest.mark.slow
def test_a_killed_run_resumes_with_only_the_missing_steps_and_equals_dask_on_postgres(tmp_path_factory, monkeypatch):
    root = tmp_path_factory.mktemp("distributed")
    sim = run_sim(root, subjects=1, sequences=1, seconds=2.0)
    home, out = root / "home_default", root / "out_default"
    env = cli_env(sim, out, home, REPO / "dagster_home" / "dagster.yaml")
    done = kill_the_chain_after_stage1(env, home)
    assert {"subject_shape", "skin_to_sensor_offsets", "synced_streams", "stage1_fit"} <= set(done)
    assert "sequence_evaluation" not in done
    folder = out / "P0" / "00_arm_rotations"
    kept = {a: (folder / f"{a}.npz").read_bytes() for a in done}
    for artefact in folder.glob("*.npz"):  # whatever is on disk is whole
        read_arrays(artefact)
    resumed = emdb_run({**env, "EMDB_EXECUTOR": "in_process"})  # the rest in one process: no step starts
    planned = next(line for line in resumed.splitlines() if line.startswith(f"emdb-run: sequences {KEY}: "))
    assert set(planned.split(": ")[2].split(", ")) == set(CHAIN) - set(done)
    with dg.DagsterInstance.from_config(str(home)) as instance:
        counts = {a: len(instance.fetch_materializations(
            dg.AssetRecordsFilter(asset_key=dg.AssetKey(a), asset_partitions=[KEY]), limit=10).records) for a in CHAIN}
    assert counts == {a: 1 for a in CHAIN}  # what was done is not run again; what was missing ran once
    assert {a: (folder / f"{a}.npz").read_bytes() for a in done} == kept
    assert emdb_run(env).splitlines() == [f"emdb-run: {level}: up to date" for level in  # Dagster's state: no work
                                          ("rig", "subjects", "sequences", "reports", "releases", "dataset")]
    with postgres_server() as url:
        emdb_run(cli_env(sim, root / "out_dask", root / "home_dask", REPO / "deploy" / "postgres" / "dagster.yaml",
                         EMDB_EXECUTOR="dask", EMDB_DASK_WORKERS="2", EMDB_POSTGRES_URL=url))
        monkeypatch.setenv("EMDB_POSTGRES_URL", url)
        with dg.DagsterInstance.from_config(str(root / "home_dask")) as instance:
            storage = type(instance.run_storage).__name__
            runs = instance.get_runs()
            logs = [e for r in runs if r.job_name not in OBSERVATIONS for e in instance.all_logs(r.run_id)]
    assert storage == "PostgresRunStorage"
    assert len(runs) == 8 and all(r.status == dg.DagsterRunStatus.SUCCESS for r in runs)  # 2 observations, 6 levels
    kinds = [e.dagster_event.event_type for e in logs if e.dagster_event]
    submitted = [e.message for e in logs if e.dagster_event and e.dagster_event.event_type ==
                 dg.DagsterEventType.STEP_WORKER_STARTING]
    assert len(submitted) == kinds.count(dg.DagsterEventType.STEP_SUCCESS) > 15
    assert all("Dask scheduler tcp://127.0.0.1:" in m for m in submitted)  # every level's step ran on a Dask worker
    default, dask = file_hashes(root / "out_default"), file_hashes(root / "out_dask")
    seq = "P0/00_arm_rotations"
    expected = {f"{seq}/{name}.npz" for name in ("synced_streams", "subject_shape", "skin_to_sensor_offsets",
                                                  "stage1_fit", "stage2_fit", "stage2_smoothed")}
    expected |= {f"{seq}/sequence_evaluation.parquet", "reports/accuracy_report.parquet", "rig/em_source_offsets.npz",
                 "P0/phone_pose_accuracy.npz", f"release/{seq}/P0_00_arm_rotations_data.pkl", "release/index.json"}
    assert expected <= set(default)
    videos = sorted(k for k in default if k.endswith(".mp4"))
    assert videos == [f"release/{seq}/P0_00_arm_rotations_video.mp4"]
    assert {k: v for k, v in dask.items() if k not in videos} == {k: v for k, v in default.items() if k not in videos}
    for name in videos:  # H.264 bytes vary with the load; the pictures do not
        a, b = (decoded(root / out / name) for out in ("out_default", "out_dask"))
        psnr = 10 * np.log10(255.0 ** 2 / max(float(np.mean((a.astype(float) - b) ** 2)), 1e-12))
        assert a.shape == b.shape and psnr > 32.0  # 38 dB between the two runs of a CI run
