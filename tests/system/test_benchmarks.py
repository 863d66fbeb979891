"""Benchmarks that cannot rot: every script in ``benchmarks/`` runs at its smoke size here and
must complete and write its table. What they measure is not asserted: timings belong to the
benchmark runs, not to the suite. The fit benchmarks reuse the session's simulated capture and
its calibration and fits (as they reuse their own cached work folders), so a smoke run costs its
own work only."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import table_rows

REPO = Path(__file__).resolve().parents[2]
BENCHMARKS = REPO / "benchmarks"

# script -> its smoke-size arguments ({data}: the work folder, {out}: the table it must write) and
# the folder of {data} that gets a copy of the session's calibration and fits (None: its own capture)
SMOKE = {
    # its own capture from one of the project's example recorded-motion files
    "bench_fidelity.py": (["--subjects", "1", "--seconds", "2.5", "--recorded", "jog_circle", "--no-ablations",
                           "--activity-seconds", "1", "--stage1-mode", "fast", "--data", "{data}", "--out", "{out}"],
                          None),
    # its own capture through emdb-run: 2 s sequences, as short as the clap allows
    "dataset_scale.py": (["--calibration", "2,2.5", "--sequences", "2", "--scaled", "", "--resolution", "160x120",
                          "--set-env", "EMDB_STAGE3_EPOCHS=1", "--work", "{data}", "--out", "{out}"], None),
    # one subject, one 2.5 s sequence through emdb-run, no recorded-motion capture
    "human_ranges.py": (["--seeds", "0", "--subjects", "1", "--sequences", "1", "--seconds", "2.5", "--recorded",
                         "--set-env", "EMDB_STAGE3_EPOCHS=1", "--work", "{data}", "--out", "{out}"], None),
    # one 2 s sequence through emdb-run at 160x120
    "event_log.py": (["--seconds", "2", "--resolution", "160x120", "--work", "{data}", "--out", "{out}"], None),
    "overlay.py": (["--frames", "2", "--width", "240", "--height", "320", "--out", "{out}"], None),
    # one subject: its scan, calibration and joint-centre movement, three registrations
    "shape_registration.py": (["--subjects", "1", "--seeds", "0", "--out", "{out}"], None),
    "raw_observation.py": (["--gb", "0.001", "--sequences", "3", "--frames", "30", "--work", "{data}",
                            "--out", "{out}"], None),
    "viewer.py": (["--seconds", "2", "--work", "{data}", "--out", "{out}"], None),
    "stage3.py": (["--epochs", "1", "--profile-epochs", "1", "--threads", "1", "--data", "{data}", "--out", "{out}"],
                  "out_cpu_cpu"),
    "stage_fits.py": (["--frames", "4", "--threads", "1", "--in-process", "--data", "{data}", "--out", "{out}"],
                      "outputs"),
}
# reads a pipeline run's outputs: run on the session's in test_public_tools.py
NEEDS_PIPELINE = {"independent_evaluation.py"}
# waits out cron ticks of a running daemon (minutes whatever its size); what it measures is tested
# without the daemon in tests/unit/test_run_monitoring.py and tests/pipeline/test_dagster_defs.py
ON_A_DAEMON = {"automation_daemon.py"}


def test_every_benchmark_has_a_smoke_size():
    assert {p.name for p in BENCHMARKS.glob("*.py")} == set(SMOKE) | NEEDS_PIPELINE | ON_A_DAEMON


def seed_work_folder(data: Path, sim, outputs: Path, folder: str) -> None:
    """``data`` as a benchmark's cached work folder: the session's raw capture and ground truth
    (linked, marked complete) and a copy of its calibration and fits under ``folder``."""
    (data / "raw").mkdir(parents=True)
    for entry in sim.out.iterdir():
        (data / "raw" / entry.name).symlink_to(entry)
    (data / "ground_truth").symlink_to(sim.gt_out)
    for marker in (data / ".complete", data / "raw" / ".complete"):
        marker.touch()
    for artefact in [*outputs.glob("rig/*.npz"), *outputs.glob("P*/*/*.npz")]:
        target = data / folder / artefact.relative_to(outputs)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(artefact, target)


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(SMOKE))
def test_benchmark_runs_at_its_smoke_size(script, tmp_path, request):
    args, seeded = SMOKE[script]
    data, out = tmp_path / "data", tmp_path / "table.md"
    if seeded:
        sim, (outputs, _) = request.getfixturevalue("sim"), request.getfixturevalue("fitted")
        seed_work_folder(data, sim, outputs, seeded)
    done = subprocess.run([sys.executable, BENCHMARKS / script, *(a.format(data=data, out=out) for a in args)],
                          cwd=REPO, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-4000:]
    assert table_rows(out), out.read_text()
