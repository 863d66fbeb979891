"""Dataset scale: what an EMDB-sized capture costs through the whole pipeline on this machine.

Two simulated captures go through the project's own run plan (``emdb-run``, its defaults, a fresh
Dagster instance each), while the memory of every process is sampled:

- the *calibration* capture: a few short sequences of different lengths, studio and outdoor;
- the *scaled* capture: EMDB's proportions scaled down, subjects each with a studio sequence and
  outdoor ones, from a few hundred to over a thousand frames (EMDB: 16 % of the frames in the
  studio; the default here: 25 %).

From Dagster's event log, each step's duration gives a cost model per asset: a fixed cost per step
plus a cost per frame of its sequence (per-sequence assets), a constant (rig and subject assets) or
a cost per frame of the whole capture (dataset assets), with a fixed cost per run and the plan's own
cost (start, registration, observation, planning) on top. Each level's runs are scheduled on the
plan's workers in its order, as ``emdb-run`` does. Fitted on the calibration run, the model predicts
the scaled run, which is then measured (goal: within 15 %). Fitted on both, it extrapolates to EMDB
as the supplementary's Tables 5 and 6 list it (81 sequences, 104,963 frames, 10 subjects; stage 3,
where it is the refinement, as its own line). Writes ``benchmarks/results/dataset_scale.md``.

    .venv/bin/python benchmarks/dataset_scale.py [--calibration 2,6,4,2,3,5] [--scaled 10,35,10,25]
        [--sequences 3 --scaled-sequences 2] [--resolution 320x240] [--work DIR] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import dagster as dg
import numpy as np
import psutil
from support.results import write_results
from support.runs import EMDB_RUN, fresh_run_env

from emdb_assets.assets.release import REFINED_FIT
from emdb_assets.jobs import LEVELS
from emdb_core.ingest.layout import sequence_key
from emdb_core.synthetic.simulate import SMALL_CAPTURE, SimConfig, simulate

REPO = Path(__file__).resolve().parents[1]
HERE = REPO / "benchmarks"
FPS = 30.0
STUDIO = "MVS"
# EMDB, as the supplementary's Tables 5 and 6 list it: per subject, each sequence's location and frames
EMDB = {
    "P0": [("MVS", 381), ("MVS", 554), ("MVS", 543), ("MVS", 661), ("MVS", 667), ("MVS", 635), ("I", 858),
           ("O", 1277), ("O", 591), ("O", 2009), ("O", 1183)],
    "P1": [("MVS", 951), ("MVS", 991), ("O", 4028), ("O", 1284), ("O", 1348), ("O", 1365)],
    "P2": [("MVS", 574), ("MVS", 577), ("I", 1299), ("O", 2713), ("O", 1272), ("O", 1438), ("O", 1086), ("O", 3280)],
    "P3": [("MVS", 528), ("MVS", 557), ("I/O", 1448), ("O", 1836), ("O", 1205), ("O", 1128), ("O", 1216),
           ("O", 1084), ("O", 1433)],
    "P4": [("MVS", 541), ("I", 1226), ("O", 2160), ("O", 881)],
    "P5": [("MVS", 500), ("MVS", 600), ("I", 2661), ("I", 1762), ("I", 1291), ("I", 1400), ("I", 1381)],
    "P6": [("MVS", 994), ("MVS", 1005), ("O", 677), ("O", 1959), ("O", 1559), ("O", 1532), ("O", 1427), ("O", 509)],
    "P7": [("MVS", 967), ("MVS", 1045), ("O", 2179), ("O", 1120), ("O", 1558), ("O", 1332), ("O", 1839), ("O", 1693),
           ("O", 1914)],
    "P8": [("MVS", 1035), ("MVS", 1007), ("O", 1704), ("O", 1981), ("O", 1808), ("O", 801), ("O", 1606), ("O", 656)],
    "P9": [("MVS", 1045), ("MVS", 970), ("O", 707), ("O", 1264), ("O", 1814), ("O", 1117), ("O", 1768), ("O", 728),
           ("O", 1083), ("O", 1917), ("O", 2240)],
}


@dataclass(frozen=True)
class Sequence:
    """One sequence of a capture plan: its partition key, location and phone frames."""

    key: str
    location: str
    frames: int


@dataclass
class Capture:
    """A capture plan: its sequences (in the plan's order) and subjects."""

    sequences: list[Sequence]
    subjects: list[str]

    @property
    def frames(self) -> int:
        return sum(s.frames for s in self.sequences)

    @classmethod
    def of_simulation(cls, sim: SimConfig) -> Capture:
        seqs = [Sequence(sequence_key(s.name, q.name), q.location, round(q.seconds * FPS))
                for s in sim.plan() for q in s.sequences]
        return cls(sorted(seqs, key=lambda q: q.key), [s.name for s in sim.plan()])

    @classmethod
    def emdb(cls) -> Capture:
        seqs = [Sequence(f"{p}_{i:02d}", loc, n) for p, rows in EMDB.items() for i, (loc, n) in enumerate(rows)]
        return cls(seqs, list(EMDB))


@dataclass
class Step:
    """One asset's step (stage 3: its steps summed) in one run: seconds and peak RSS [MB]."""

    asset: str
    level: str
    partition: str | None
    seconds: float
    rss_mb: float
    fitted: bool = True  # False: an ablation outside the studio, materialised without a fit


@dataclass
class Measured:
    """A measured ``emdb-run``: its wall time, steps, runs and what the plan itself cost."""

    capture: Capture
    wall_s: float
    up_to_date_s: float  # a second call with nothing to do: start, registration, observation, planning
    steps: list[Step]
    runs: dict[str, list[float]] = field(default_factory=dict)  # level -> run durations, in the plan's order
    run_overhead_s: list[float] = field(default_factory=list)  # per run: its duration minus its steps'
    peak_total_mb: float = 0.0


class MemorySampler(threading.Thread):
    """RSS of a process and its descendants every ``interval`` s: ``samples[pid]`` = [(t, MB)]."""

    def __init__(self, pid: int, interval: float = 0.5) -> None:
        super().__init__(daemon=True)
        self.root, self.interval, self.stop = psutil.Process(pid), interval, threading.Event()
        self.samples: dict[int, list[tuple[float, float]]] = defaultdict(list)
        self.peak_total_mb = 0.0

    def run(self) -> None:
        while not self.stop.is_set():
            total = 0.0
            try:
                procs = [self.root, *self.root.children(recursive=True)]
            except psutil.NoSuchProcess:
                return
            now = time.time()
            for p in procs:
                try:
                    mb = p.memory_info().rss / 2**20
                except psutil.Error:
                    continue
                self.samples[p.pid].append((now, mb))
                total += mb
            self.peak_total_mb = max(self.peak_total_mb, total)
            self.stop.wait(self.interval)

    def peak(self, pid: int, start: float, end: float) -> float:
        """Peak RSS [MB] of process ``pid`` sampled in [start, end] (0: no sample, a step under the interval)."""
        return max((mb for t, mb in self.samples.get(pid, []) if start <= t <= end), default=0.0)


def run_plan(sim: SimConfig, work: Path, name: str, env: dict[str, str]) -> Measured:
    """``emdb-run`` on ``sim`` with a fresh instance and output root, then once more (up to date)."""
    home = work / f"home_{name}"
    full_env = fresh_run_env(sim, home, work / f"out_{name}", work / "no_predictions", env)
    command = [EMDB_RUN]
    start = time.perf_counter()
    with open(work / f"{name}.log", "w") as log:
        proc = subprocess.Popen(command, cwd=REPO, env=full_env, stdout=log, stderr=subprocess.STDOUT)
        sampler = MemorySampler(proc.pid)
        sampler.start()
        code = proc.wait()
        sampler.stop.set()
    wall = time.perf_counter() - start
    if code != 0:
        raise SystemExit(f"{name}: emdb-run failed (exit {code}); see {work / f'{name}.log'}")
    start = time.perf_counter()
    again = subprocess.run(command, cwd=REPO, env=full_env, capture_output=True, text=True)
    up_to_date = time.perf_counter() - start
    if again.returncode != 0 or "up to date" not in again.stdout:
        raise SystemExit(
            f"{name}: the second emdb-run was not up to date:\n{again.stdout[-2000:]}{again.stderr[-2000:]}"
        )
    measured = Measured(Capture.of_simulation(sim), wall, up_to_date, [], peak_total_mb=sampler.peak_total_mb)
    read_events(home, measured, sampler)
    return measured


def read_events(home: Path, measured: Measured, sampler: MemorySampler) -> None:
    """Fill ``measured`` from the level runs in the instance at ``home``."""
    levels = {level.name for level in LEVELS}
    with dg.DagsterInstance.from_config(str(home)) as instance:
        records = sorted(instance.get_run_records(), key=lambda r: r.create_timestamp)
        runs = [r.dagster_run for r in records if r.dagster_run.job_name in levels]
        for run in runs:
            started: dict[str, float] = {}
            per_asset: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
            skipped: set[str] = set()
            bounds = []
            for entry in instance.all_logs(run.run_id):
                event = entry.dagster_event
                if event is None:
                    continue
                kind, t = event.event_type, entry.timestamp
                if kind in (dg.DagsterEventType.RUN_START, dg.DagsterEventType.RUN_SUCCESS):
                    bounds.append(t)
                elif kind == dg.DagsterEventType.STEP_START:
                    started[event.step_key] = t
                elif kind == dg.DagsterEventType.STEP_SUCCESS:
                    asset = event.step_key.split(".")[0]  # stage3_fit.stage3_chunk[0] -> stage3_fit
                    acc = per_asset[asset]
                    acc[0] += t - started[event.step_key]
                    acc[1] = max(acc[1], sampler.peak(event.pid, started[event.step_key], t))
                elif kind == dg.DagsterEventType.ASSET_MATERIALIZATION:
                    fitted = event.event_specific_data.materialization.metadata.get("fitted")
                    if fitted is not None and str(fitted.value).startswith("no:"):
                        skipped.add(event.asset_key.to_user_string())
            partition = run.tags.get("dagster/partition")
            measured.steps += [
                Step(a, run.job_name, partition, s, rss, a not in skipped) for a, (s, rss) in per_asset.items()
            ]
            duration = bounds[-1] - bounds[0]
            measured.runs.setdefault(run.job_name, []).append(duration)
            measured.run_overhead_s.append(duration - sum(s for s, _ in per_asset.values()))


@dataclass(frozen=True)
class Cost:
    """Seconds of one asset's step: ``fixed + per_frame × frames`` (its sequence's frames, the
    capture's for dataset assets, none for rig and subject assets)."""

    fixed: float
    per_frame: float
    observations: int

    def __call__(self, frames: int) -> float:
        return self.fixed + self.per_frame * frames


def fit_cost(points: list[tuple[int, float]], proportional: bool = True) -> Cost:
    """Least squares through (frames, seconds); with one distinct frame count, proportional to the
    frames (``proportional``, frames > 0) or constant."""
    x, y = np.array([p[0] for p in points], float), np.array([p[1] for p in points], float)
    if len(set(x)) >= 2:
        per_frame, fixed = np.polyfit(x, y, 1)
        if fixed < 0:  # the line through the origin: no negative fixed cost
            fixed, per_frame = 0.0, float(x @ y / (x @ x))
        return Cost(float(fixed), float(per_frame), len(x))
    if proportional and x[0] > 0:
        return Cost(0.0, float(y.mean() / x[0]), len(x))
    return Cost(float(y.mean()), 0.0, len(x))


@dataclass
class Model:
    """The cost model: per (asset, location class) a :class:`Cost`, each asset's level and scope,
    the fixed cost per run, and the plan's own cost: ``plan`` (an up-to-date call: start,
    registration, observation and planning, by the capture's frames; constant from one capture)
    plus ``plan_per_run`` × runs (worker processes, each run's planning and launch)."""

    costs: dict[tuple[str, str], Cost]
    level_of: dict[str, str]
    scope_of: dict[str, str]
    run_fixed: float
    plan: Cost
    plan_per_run: float
    rss_mb: dict[str, float]
    parallel: int

    @classmethod
    def fit(cls, runs: list[Measured], parallel: int) -> Model:
        points: dict[tuple[str, str], list[tuple[int, float]]] = defaultdict(list)
        level_of, scope_of, rss = {}, {}, defaultdict(float)
        plan, plan_per_run = [], []
        for m in runs:
            seqs = {s.key: s for s in m.capture.sequences}
            for step in m.steps:
                scope = "sequence" if step.partition in seqs else "subject" if step.partition else \
                    "rig" if step.level == "rig" else "capture"
                seq = seqs.get(step.partition)
                frames = frames_of(step.asset, scope, seq, m.capture)
                points[step.asset, cost_class(step.asset, seq, m.capture, parallel, step.fitted)].append(
                    (frames, step.seconds))
                level_of[step.asset], scope_of[step.asset] = step.level, scope
                rss[step.asset] = max(rss[step.asset], step.rss_mb)
            n_runs = sum(len(v) for v in m.runs.values())
            rest = m.wall_s - sum(makespan(v, parallel) for v in m.runs.values()) - m.up_to_date_s
            plan.append((m.capture.frames, m.up_to_date_s))
            plan_per_run.append(max(rest, 0.0) / n_runs)
        overheads = [o for m in runs for o in m.run_overhead_s]
        return cls({k: fit_cost(v) for k, v in points.items()}, level_of, scope_of, float(np.mean(overheads)),
                   fit_cost(plan, proportional=False), float(np.mean(plan_per_run)), dict(rss), parallel)

    def cost(self, asset: str, seq: Sequence | None, capture: Capture) -> float:
        """Predicted seconds of ``asset``'s step for ``seq`` (``None``: its rig, subject or
        capture step) of ``capture``."""
        klass = cost_class(asset, seq, capture, self.parallel)
        cost = self.costs.get((asset, klass)) or self.costs.get((asset, FALLBACK.get(klass, "all"))) \
            or self.costs[asset, "all"]
        return cost(frames_of(asset, self.scope_of[asset], seq, capture))

    def level_runs(self, capture: Capture, without: tuple[str, ...] = ()) -> dict[str, list[float]]:
        """Per level, the predicted seconds of each of its runs in the plan's order (``without``:
        those assets left out)."""
        assets: dict[str, list[str]] = defaultdict(list)
        for asset, level in self.level_of.items():
            if asset not in without:
                assets[level].append(asset)
        out = {}
        for level, names in assets.items():
            scope = self.scope_of[names[0]]
            partitions = capture.sequences if scope == "sequence" else [None] * (
                len(capture.subjects) if scope == "subject" else 1)
            out[level] = [self.run_fixed + sum(self.cost(a, p, capture) for a in names) for p in partitions]
        return out

    def wall(self, capture: Capture, parallel: int, without: tuple[str, ...] = ()) -> float:
        """Predicted seconds of ``emdb-run`` on ``capture`` (``without``: those assets left out)."""
        runs = self.level_runs(capture, without)
        n_runs = sum(len(v) for v in runs.values())
        return (
            self.plan(capture.frames) + self.plan_per_run * n_runs + sum(makespan(v, parallel) for v in runs.values())
        )


ABLATIONS = ("stage2_fit_no_rec", "stage2_fit_no_prior")  # fitted on studio sequences only (the default)
PER_SUBJECT = ("subject_shape", "skin_to_sensor_offsets")  # keyed by sequence, computed once per subject
STAGE3 = ("stage3_fit",)
FALLBACK = {"later": "first", "skipped": "all"}  # a class with no observation costs as this one


def cost_class(asset: str, seq: Sequence | None, capture: Capture, parallel: int, fitted: bool | None = None) -> str:
    """Which cost a step follows: ``skipped`` for an ablation materialised without a fit (outside
    the studio); for a subject's once-computed assets ``first`` for the subject's first
    ``parallel`` sequences in the plan's order (the one that computes it and those waiting for it
    side by side) and ``later`` for the rest (they read it); else ``all``."""
    if asset in ABLATIONS and (fitted is False or (fitted is None and seq is not None and seq.location != STUDIO)):
        return "skipped"
    if asset in PER_SUBJECT and seq is not None:
        subject = seq.key.split("_")[0]
        same = [s.key for s in capture.sequences if s.key.split("_")[0] == subject]
        return "first" if same.index(seq.key) < parallel else "later"
    return "all"


def frames_of(asset: str, scope: str, seq: Sequence | None, capture: Capture) -> int:
    """The frames an asset's cost grows with: its sequence's, the capture's for dataset assets,
    none for rig, subject and once-per-subject assets."""
    if scope == "sequence" and asset not in PER_SUBJECT:
        return seq.frames
    return capture.frames if scope == "capture" else 0


def makespan(durations: list[float], workers: int) -> float:
    """Wall seconds of ``durations`` run in order on ``workers`` (each next one on the first free)."""
    free = [0.0] * max(1, min(workers, len(durations)))
    for d in durations:
        i = int(np.argmin(free))
        free[i] += d
    return max(free, default=0.0)


def capture_config(work: Path, name: str, lengths: list[float], sequences: int, resolution: tuple[int, int],
                   seed: int) -> SimConfig:
    subjects = max(1, len(lengths) // sequences)
    return SimConfig(out=work / name / "raw", gt_out=work / name / "ground_truth", subjects=subjects,
                     sequences=sequences, sequence_seconds=tuple(lengths), seed=seed,
                     **dict(SMALL_CAPTURE, width=resolution[0], height=resolution[1]))


def simulated(sim: SimConfig) -> SimConfig:
    """``sim``, simulated unless a complete simulation of the same plan is there already."""
    done, plan = sim.out / ".complete", repr((sim.plan(), sim.width, sim.height, sim.seed))
    if not done.is_file() or done.read_text() != plan:
        shutil.rmtree(sim.out, ignore_errors=True)
        shutil.rmtree(sim.gt_out, ignore_errors=True)
        for step in simulate(sim):
            print(f"simulated {step}", flush=True)
        done.write_text(plan)
    return sim


def report(model: Model, calibration: Measured, scaled: Measured | None, predicted_scaled: float | None,
           parallel: int, args: argparse.Namespace) -> str:
    emdb = Capture.emdb()
    n_studio = sum(s.location == STUDIO for s in emdb.sequences)
    lines = [
        f"### Dataset scale: {os.cpu_count()} CPUs, `emdb-run` with {parallel} runs at a time, phone {args.resolution}",
        "",
        f"Calibration capture: {len(calibration.capture.sequences)} sequences, {calibration.capture.frames} frames, "
        f"measured {calibration.wall_s:.0f} s (up to date again: {calibration.up_to_date_s:.0f} s).",
    ]
    if scaled is not None and predicted_scaled is not None:
        err = 100 * (predicted_scaled - scaled.wall_s) / scaled.wall_s
        lines.append(f"Scaled capture: {len(scaled.capture.sequences)} sequences, {scaled.capture.frames} frames, "
                     f"{sum(s.location == STUDIO for s in scaled.capture.sequences)} in the studio; predicted from the "
                     f"calibration run **{predicted_scaled:.0f} s**, measured **{scaled.wall_s:.0f} s** "
                     f"({err:+.1f} %; goal within 15 %). Peak memory of all processes together "
                     f"{scaled.peak_total_mb:.0f} MB.")
    else:
        lines.append("Scaled capture: not run (`--scaled` empty).")
    lines += [
        "",
        f"Cost model (fitted on {'both runs' if scaled else 'the calibration run'}), and EMDB "
        f"({len(emdb.sequences)} sequences, {emdb.frames} frames, {len(emdb.subjects)} subjects, {n_studio} studio "
        "sequences): CPU-seconds of each asset over the whole dataset.",
        "",
        "| asset | level | per | fixed s | ms per frame | observations | peak RSS MB | EMDB CPU-h |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for asset in sorted(model.level_of, key=lambda a: ([lv.name for lv in LEVELS].index(model.level_of[a]), a)):
        scope = model.scope_of[asset]
        cost = model.costs.get((asset, "all")) or model.costs.get((asset, "first")) or model.costs[asset, "skipped"]
        seqs = emdb.sequences if scope == "sequence" else [None] * (len(emdb.subjects) if scope == "subject" else 1)
        total = sum(model.cost(asset, s, emdb) for s in seqs)
        per = {"sequence": "sequence", "subject": "subject", "rig": "capture", "capture": "capture"}[scope]
        lines.append(f"| {asset} | {model.level_of[asset]} | {per} | {cost.fixed:.1f} | {1000 * cost.per_frame:.1f} | "
                     f"{cost.observations} | {model.rss_mb.get(asset, 0):.0f} | {total / 3600:.2f} |")
    seq_assets = [a for a, s in model.scope_of.items() if s == "sequence"]
    fixed = model.run_fixed * 2 + sum(
        (model.costs.get((a, "all")) or model.costs.get((a, "later")) or model.costs[a, "first"]).fixed
        for a in seq_assets)
    per_1000 = sum(1000 * model.costs[a, "all"].per_frame for a in seq_assets if (a, "all") in model.costs)
    total = model.wall(emdb, parallel)
    without_stage3 = model.wall(emdb, parallel, STAGE3)
    lines += [
        "",
        f"Fixed cost of a studio sequence (its two runs and every step's fixed part): {fixed:.0f} s against "
        f"{per_1000:.0f} s of compute at 1,000 frames ({100 * fixed / per_1000:.1f} %; goal under 10 %). "
        f"Per run {model.run_fixed:.1f} s; the plan itself {model.plan.fixed:.0f} s + "
        f"{1000 * model.plan.per_frame:.1f} ms per frame of the capture + {model.plan_per_run:.1f} s per run.",
        "",
        "| EMDB on this machine | hours |",
        "|---|---|",
        f"| whole default chain, EMP made from {REFINED_FIT} (goal ≤ 8 h) | {total / 3600:.1f} |",
    ]
    if any(a in model.level_of for a in STAGE3):
        lines += [f"| without stage 3 | {without_stage3 / 3600:.1f} |",
                  f"| stage 3 alone (its own line) | {(total - without_stage3) / 3600:.1f} |"]
    return "\n".join(lines) + "\n"


def lengths(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--calibration", type=lengths, default=lengths("2,6,4,2,3,5"),
                    help="seconds of the calibration capture's sequences, --sequences per subject, the first of each "
                         "in the studio")
    ap.add_argument("--sequences", type=int, default=3, help="sequences per subject of the calibration capture")
    ap.add_argument("--scaled", type=lengths, default=lengths("10,35,10,25"),
                    help="seconds of the scaled capture's sequences (empty: calibration only)")
    ap.add_argument("--scaled-sequences", type=int, default=2, help="sequences per subject of the scaled capture")
    ap.add_argument("--resolution", default="320x240", help="the phone's RGB resolution")
    ap.add_argument("--parallel", type=int, default=os.cpu_count() or 1, help="emdb-run's runs at a time")
    ap.add_argument("--set-env", action="append", default=[], metavar="NAME=VALUE",
                    help="environment of the runs (e.g. EMDB_STAGE3_EPOCHS=1 for a smoke run)")
    ap.add_argument("--work", type=Path, default=REPO / "data" / "dataset_scale")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "dataset_scale.md")
    a = ap.parse_args(argv)
    resolution = tuple(int(v) for v in a.resolution.split("x"))
    env = {"EMDB_PARALLEL": str(a.parallel), **dict(kv.split("=", 1) for kv in a.set_env)}
    calibration_sim = simulated(capture_config(a.work, "calibration", a.calibration, a.sequences, resolution, 1))
    calibration = run_plan(calibration_sim, a.work, "calibration", env)
    print(f"calibration run: {calibration.wall_s:.0f} s", flush=True)
    scaled = predicted = None
    if a.scaled:
        scaled_sim = simulated(capture_config(a.work, "scaled", a.scaled, a.scaled_sequences, resolution, 2))
        predicted = Model.fit([calibration], a.parallel).wall(Capture.of_simulation(scaled_sim), a.parallel)
        print(f"scaled run predicted: {predicted:.0f} s", flush=True)
        scaled = run_plan(scaled_sim, a.work, "scaled", env)
        print(f"scaled run measured: {scaled.wall_s:.0f} s", flush=True)
    model = Model.fit([calibration, *([scaled] if scaled else [])], a.parallel)
    table = report(model, calibration, scaled, predicted, a.parallel, a)
    print(table)
    write_results(a.out, table)


if __name__ == "__main__":
    main()
