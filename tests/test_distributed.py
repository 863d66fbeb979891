"""The demo's CLI materialisation (``emdb-run``) on the Dask executor, with the Dagster instance
on a real PostgreSQL server, writes artefacts byte-identical to a run on the default sqlite
instance with every step in one process (in-process executor); the H.264 release video, whose
bytes x264 does not keep under varying load, decodes to the same pictures."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
from pathlib import Path

import av
import dagster as dg
import numpy as np
import pytest
from conftest import run_sim
from postgres_server import postgres_server

REPO = Path(__file__).resolve().parents[1]
OBSERVATIONS = ("observe_sources", "observe_subject_sources")  # in the run's own process: hashing files


def materialise(sim, out: Path, home: Path, instance_yaml: Path, **env: str) -> str:
    """Run ``emdb-run`` on a new instance at ``home``; its standard output."""
    home.mkdir(parents=True, exist_ok=True)
    shutil.copy(instance_yaml, home / "dagster.yaml")
    env = {**os.environ, "DAGSTER_HOME": str(home), "EMDB_RAW_ROOT": str(sim.out), "EMDB_OUTPUT_ROOT": str(out),
           "EMDB_GT_ROOT": str(sim.gt_out), "EMDB_PREDICTIONS_ROOT": str(out / "no_predictions"), **env}
    result = subprocess.run([REPO / ".venv" / "bin" / "emdb-run"], cwd=REPO, env=env, capture_output=True, text=True,
                            timeout=1200)
    assert result.returncode == 0, result.stderr[-4000:]
    return result.stdout


def decoded(path: Path) -> np.ndarray:
    """The RGB frames (T, H, W, 3) of a video."""
    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def file_hashes(root: Path) -> dict[str, str]:
    """SHA-256 of every file under ``root`` except lock files."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.endswith(".lock")}


@pytest.mark.slow
def test_dask_executor_on_postgres_writes_the_default_artefacts(tmp_path_factory, monkeypatch):
    root = tmp_path_factory.mktemp("distributed")
    sim = run_sim(root, subjects=1, sequences=1, seconds=2.0)
    default_yaml = REPO / "dagster_home" / "dagster.yaml"  # every step in the run's process: no step start-ups
    materialise(sim, root / "out_default", root / "home_default", default_yaml, EMDB_EXECUTOR="in_process")
    again = materialise(sim, root / "out_default", root / "home_default", default_yaml)  # Dagster's state: no work
    assert again.splitlines() == [f"emdb-run: {level}: up to date" for level in
                                  ("rig", "subjects", "sequences", "reports", "releases", "dataset")]
    with postgres_server() as url:
        materialise(sim, root / "out_dask", root / "home_dask", REPO / "deploy" / "postgres" / "dagster.yaml",
                    EMDB_EXECUTOR="dask", EMDB_DASK_WORKERS="2", EMDB_POSTGRES_URL=url)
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
