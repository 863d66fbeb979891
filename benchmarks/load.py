"""Load test: the demo pipeline (``emdb-run``) on a simulated dataset of many
sequences, run once sequentially (in-process executor, one partition at a time) and once at full
concurrency (multiprocess executor, ``EMDB_PARALLEL`` partitions at a time); every file under the
two output roots must be byte-identical. Prints a table (wall time, runs, files, equality) and
writes it to ``benchmarks/results/load.md``.

    .venv/bin/python benchmarks/load.py --subjects 10 --sequences 2 --seconds 2 --parallel 4
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import time
from pathlib import Path

import dagster as dg

from emdb_core.synthetic.simulate import SimConfig, simulate

REPO = Path(__file__).resolve().parents[1]
SMALL = dict(studio_cameras=4, width=160, height=120, apriltag_seconds=3.0, studio_fps=10.0, calibration_fps=10.0)


def file_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.endswith((".lock", ".tmp"))}


def run(sim: SimConfig, work: Path, name: str, **env: str) -> dict:
    home, out = work / f"home_{name}", work / f"out_{name}"
    shutil.rmtree(home, ignore_errors=True)
    shutil.rmtree(out, ignore_errors=True)
    home.mkdir(parents=True)
    shutil.copy(REPO / "dagster_home" / "dagster.yaml", home)
    full_env = {**os.environ, "DAGSTER_HOME": str(home), "EMDB_RAW_ROOT": str(sim.out), "EMDB_OUTPUT_ROOT": str(out),
                "EMDB_GT_ROOT": str(sim.gt_out), "EMDB_PREDICTIONS_ROOT": str(work / "none"), **env}
    start = time.perf_counter()
    done = subprocess.run([REPO / ".venv" / "bin" / "emdb-run"], cwd=REPO, env=full_env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{name} run failed:\n{done.stderr[-4000:]}")
    with dg.DagsterInstance.from_config(str(home)) as instance:
        runs = instance.get_runs()
        ok = all(r.status == dg.DagsterRunStatus.SUCCESS for r in runs)
    return {"name": name, "seconds": seconds, "runs": len(runs), "all_succeeded": ok, "hashes": file_hashes(out)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subjects", type=int, default=10)
    ap.add_argument("--sequences", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--parallel", type=int, default=4)
    ap.add_argument("--work", type=Path, default=REPO / "data" / "load_test")
    a = ap.parse_args()
    sim = SimConfig(out=a.work / "raw", gt_out=a.work / "ground_truth", subjects=a.subjects, sequences=a.sequences,
                    seconds=a.seconds, **SMALL)
    if not (a.work / "raw" / ".complete").is_file():
        for step in simulate(sim):
            print(f"simulated {step}", flush=True)
        (a.work / "raw" / ".complete").touch()
    results = [run(sim, a.work, "sequential", EMDB_EXECUTOR="in_process", EMDB_PARALLEL="1"),
               run(sim, a.work, "concurrent", EMDB_EXECUTOR="multiprocess", EMDB_PARALLEL=str(a.parallel))]
    reference = results[0]["hashes"]
    lines = [f"Load test: {a.subjects} subjects × {a.sequences} sequences × {a.seconds:g} s "
             f"({a.subjects * a.sequences} sequences), {os.cpu_count()} CPUs", "",
             "| run | executor | partitions at a time | wall s | Dagster runs | all succeeded | files | identical to sequential |",
             "|---|---|---|---|---|---|---|---|"]
    for r, (executor, parallel) in zip(results, (("in_process", 1), ("multiprocess", a.parallel))):
        same = r["hashes"] == reference
        lines.append(f"| {r['name']} | {executor} | {parallel} | {r['seconds']:.0f} | {r['runs']} | {r['all_succeeded']} "
                     f"| {len(r['hashes'])} | {same} |")
    differing = sorted(k for k in set(reference) | set(results[1]["hashes"])
                       if reference.get(k) != results[1]["hashes"].get(k))
    if differing:
        lines += ["", "Differing files: " + ", ".join(differing[:20])]
    table = "\n".join(lines)
    print(table)
    (REPO / "benchmarks" / "results").mkdir(exist_ok=True)
    (REPO / "benchmarks" / "results" / "load.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
