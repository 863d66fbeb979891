"""Human ranges of motion at real speeds, through every level to the release.

Simulates, per seed, a studio capture of two subjects (a man and a woman, shapes drawn over the
population's spread) whose sequences cycle through the fast activities (a jog, jumps, a full squat,
stairs, lunges, the range-of-motion routine with the elbows at 145° and the forearms turned 80°),
and one capture made from example recorded-motion files in the AMASS layout
(:func:`~emdb_core.synthetic.recorded_motion.write_example_amass`, both genders). Each capture goes
through ``emdb-run`` (every level, its defaults: stage 1 and 2 ``fast``, the refinement that
``EMDB_REFINEMENT`` picks by default, unless ``--set-env`` says otherwise) on a fresh instance.
Prints one row per sequence: whether it reached the release, the blocking checks that stopped it
(from ``emdb-run``'s own lines), the ground truth's worst excess over the joint ranges, the
registered shape's own error (its T-pose joints against the true shape's), and from
``sequence_evaluation`` the MPJPE-PA of stage 1, stage 2 and EMP: the per-frame worst, the worst
on frames where every sensor was received (a lost packet leaves a limb unobserved, which no start
can mend), and the mean. A second table
puts stage 1 in both modes side by side on every sequence: ``fast`` as ``emdb-run`` fitted it and
``paper`` fitted from the same inputs, with the worst frame's E_S1 against its bound and the worst
MPJPE-PA. Writes ``benchmarks/results/human_ranges.md``.

    .venv/bin/python benchmarks/human_ranges.py [--seeds 0 1] [--seconds 7] [--activities ...]
        [--recorded-seconds 4] [--set-env NAME=VALUE ...] [--work DIR] [--out FILE]
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from support.results import write_results
from support.runs import EMDB_RUN, REPO, fresh_run_env, recorded_capture

from emdb_core.body.joint_ranges import excess_rad
from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import SmplSequence
from emdb_core.evaluation import metrics as M
from emdb_core.evaluation.results_table import from_table
from emdb_core.fitting.checks import finite_and_bounded
from emdb_core.fitting.inputs import load_sequence_inputs
from emdb_core.fitting.stage1 import Stage1Config, fit_stage1
from emdb_core.io.artefacts import read_arrays
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.synthetic.simulate import SMALL_CAPTURE, SimConfig, simulate

HERE = REPO / "benchmarks"
FAST = ("jog_circle", "jumps", "crouches", "stairs", "lunges", "range_of_motion")
FITS = (("stage1_fit", "stage 1"), ("stage2_fit", "stage 2"), ("emp_fit", "EMP"))


def emdb_run(sim: SimConfig, work: Path, env: dict[str, str]) -> tuple[int, str]:
    """``emdb-run`` (every level) on ``sim`` with a fresh instance and output root; exit code and output."""
    full_env = fresh_run_env(sim, work / "home", work / "out", work / "no_predictions", env)
    done = subprocess.run([EMDB_RUN], cwd=REPO, env=full_env, capture_output=True, text=True)
    (work / "emdb-run.log").write_text(done.stdout + done.stderr)
    return done.returncode, done.stdout + done.stderr


def shape_error_mm(model: BodyModel, betas: np.ndarray, true_betas: np.ndarray) -> float:
    """Mean distance [mm] of the 24 joints of ``betas`` from those of ``true_betas``, both in the
    T-pose with the pelvis at the origin: what the registered shape alone moves the skeleton."""
    def joints(b: np.ndarray) -> np.ndarray:
        j = numpy_forward(model, np.zeros((1, 3)), np.zeros((1, 69)), np.zeros((1, 3)), b)["joints"][0]
        return j - j[0]

    return float(1000 * np.linalg.norm(joints(betas) - joints(true_betas), axis=1).mean())


def sequence_rows(sim: SimConfig, work: Path, log: str, capture: str) -> list[list[str]]:
    """One row per sequence of ``sim`` (see the module)."""
    rows = []
    for subject in sim.plan():
        model = BodyModel(subject.gender)
        for seq in subject.sequences:
            key = f"{subject.name}_{seq.name}"
            out = work / "out" / subject.name / seq.name
            released = (work / "out" / "release" / subject.name / seq.name / f"{key}_data.pkl").is_file()
            stops = sorted({m.group(1) for m in re.finditer(rf"emdb-run: \S+ {key}: check (\S+ \S+) failed", log)})
            truth = read_emdb_pickle(sim.gt_out / subject.name / seq.name / f"{key}_data.pkl")
            # emdb-run runs no later level after one with a failed run: a sequence that passed all
            # its checks then waits for the release level
            waiting = not released and not stops and (out / "emp_fit.npz").is_file()
            cells = [capture, key, subject.gender, seq.activity,
                     "yes" if released else "not run (another sequence stopped the level)" if waiting else "no",
                     "; ".join(stops) or "none", f"{np.degrees(excess_rad(truth['smpl']['poses_body']).max()):.1f}",
                     f"{shape_error_mm(model, read_arrays(shape)['betas'], truth['smpl']['betas']):.1f}"
                     if (shape := out / "subject_shape.npz").is_file() else "–"]
            table, streams = out / "sequence_evaluation.parquet", out / "synced_streams.npz"
            results = from_table(pq.read_table(table)) if table.is_file() else {}
            # the evaluated (good) frames on which every sensor was received
            complete = read_arrays(streams)["valid"].all(axis=1)[truth["good_frames_mask"]] if streams.is_file() \
                else None
            for name, _ in FITS:
                if ("accuracy", name) not in results:
                    cells.append("–")
                    continue
                err = results[("accuracy", name)][0].per_frame["mpjpe_pa_mm"]
                cells.append(f"{np.max(err):.1f} / {np.max(err[complete]):.1f} / {np.mean(err):.1f}")
            rows.append(cells)
    return rows


def stage1_rows(sim: SimConfig, work: Path, capture: str) -> list[list[str]]:
    """Stage 1 in both modes on every calibrated sequence of ``sim``: ``fast`` as ``emdb-run``
    fitted it, ``paper`` fitted here from the same inputs. Per mode the worst frame's E_S1 against
    its bound and the frames over it, and the worst MPJPE-PA on the frames where every sensor was
    received (all frames, against the ground truth)."""
    rows = []
    for subject in sim.plan():
        sensors = BodySensors(BodyModel(subject.gender))
        for seq in subject.sequences:
            key, out = f"{subject.name}_{seq.name}", work / "out" / subject.name / seq.name
            if not (out / "stage1_fit.npz").is_file():
                continue
            inputs = load_sequence_inputs(sim.out / subject.name / seq.name, out / "synced_streams.npz",
                                          out / "subject_shape.npz", out / "skin_to_sensor_offsets.npz")
            truth = read_emdb_pickle(sim.gt_out / subject.name / seq.name / f"{key}_data.pkl")["smpl"]
            true_joints = numpy_forward(sensors.model, truth["poses_root"], truth["poses_body"], truth["trans"],
                                        truth["betas"])["joints"]
            complete = inputs.valid.all(axis=1)
            fits = {"fast": SmplSequence.from_arrays(read_arrays(out / "stage1_fit.npz")),
                    "paper": fit_stage1(sensors, inputs, Stage1Config(mode="paper"))}
            for mode, fit in fits.items():
                energy = finite_and_bounded(fit, "stage1").figures
                joints = numpy_forward(sensors.model, fit.poses_root, fit.poses_body, fit.trans, fit.betas)["joints"]
                err = M.mpjpe_pa_mm(joints, true_joints)
                rows.append([capture, key, seq.activity, mode,
                             f"{energy['max_frame_energy']:.3f} / {energy['frame_energy_bound']:.3f}",
                             str(energy["frames_over_bound"]), f"{err[complete].max():.1f}", f"{err.max():.1f}"])
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="one procedural capture per seed")
    ap.add_argument("--seconds", type=float, default=7.0, help="each procedural sequence (2.1 s preamble, 2 s fade-in)")
    ap.add_argument("--subjects", type=int, default=2, help="per seed, men and women alternating")
    ap.add_argument("--sequences", type=int, default=3, help="per subject")
    ap.add_argument("--activities", nargs="+", default=list(FAST), help="cycled through the sequences")
    ap.add_argument("--recorded", nargs="*", default=["jog_circle", "crouches", "range_of_motion", "jumps"],
                    help="activities written as example AMASS files (none: no recorded-motion capture)")
    ap.add_argument("--recorded-seconds", type=float, default=4.0, help="each file (the sequence adds the preamble)")
    ap.add_argument("--resolution", default="160x120", help="phone RGB WIDTHxHEIGHT")
    ap.add_argument("--set-env", action="append", default=[], metavar="NAME=VALUE",
                    help="environment of emdb-run's steps, e.g. EMDB_STAGE3_EPOCHS=10")
    ap.add_argument("--work", type=Path, default=HERE / ".cache" / "human_ranges")
    ap.add_argument("--reuse", action="store_true", help="keep the captures whose emdb-run finished in --work")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "human_ranges.md")
    args = ap.parse_args(argv)
    width, height = (int(v) for v in args.resolution.split("x"))
    env = dict(e.split("=", 1) for e in args.set_env)
    small = dict(SMALL_CAPTURE, width=width, height=height)
    # each seed turns the activities on by one subject's share, so the seeds give every activity to both genders
    turn = args.sequences
    captures = [(f"seed {s}", args.work / f"seed{s}",
                 dict(subjects=args.subjects, sequences=args.sequences, studio_sequences=args.sequences,
                      seconds=args.seconds, activities=tuple(np.roll(args.activities, -turn * i)), seed=s))
                for i, s in enumerate(args.seeds)]
    if args.recorded:
        motions = recorded_capture(args.work, tuple(args.recorded), args.recorded_seconds, args.seeds[0])
        captures.append(("recorded", args.work / "recorded", dict(motions=motions, studio_sequences=len(motions))))
    rows, s1_rows, notes, start = [], [], [], time.time()
    for name, work, kw in captures:
        sim = SimConfig(out=work / "raw", gt_out=work / "ground_truth", **small, **kw)
        done = work / "emdb-run.done"
        if args.reuse and done.is_file():
            code, seconds = done.read_text().split()
            log = (work / "emdb-run.log").read_text()
            notes.append(f"{name}: emdb-run exit {code} in {seconds} s (an earlier run, reused)")
        else:
            shutil.rmtree(work, ignore_errors=True)
            for step in simulate(sim):
                print(f"{name}: simulated {step}", flush=True)
            t0 = time.time()
            code, log = emdb_run(sim, work, env)
            done.write_text(f"{code} {time.time() - t0:.0f}")
            notes.append(f"{name}: emdb-run exit {code} in {time.time() - t0:.0f} s")
        print(notes[-1], flush=True)
        rows += sequence_rows(sim, work, log, name)
        s1_rows += stage1_rows(sim, work, name)
    header = ["capture", "sequence", "gender", "activity", "released", "stopped by", "truth beyond range [deg]",
              "registered shape's joint error [mm]",
              *[f"{label} MPJPE-PA worst / worst with all sensors / mean [mm]" for _, label in FITS]]
    released = sum(r[4] == "yes" for r in rows)
    md = (f"### Human ranges through every level: {released} of {len(rows)} sequences released\n\n"
          f"Phone {args.resolution}, {args.seconds:g} s procedural sequences, {args.recorded_seconds:g} s recorded "
          f"ones; emdb-run's defaults{', with ' + ', '.join(args.set_env) if args.set_env else ''}. "
          "MPJPE-PA per frame over the good frames against the simulator's ground truth.\n\n"
          "| " + " | ".join(header) + " |\n|" + "---|" * len(header) + "\n"
          + "".join("| " + " | ".join(r) + " |\n" for r in rows)
          + "\n" + "; ".join(notes) + f". Wall time {time.time() - start:.0f} s.\n\n"
          "### Stage 1 in both modes: the worst frame\n\n"
          "`fast` as emdb-run fitted it, `paper` fitted from the same calibrated inputs. E_S1 per frame against "
          "the bound of `finite_and_bounded` (E_rec of 12 sensors at the 99.9th percentile); MPJPE-PA over all "
          "frames against the ground truth.\n\n"
          "| capture | sequence | activity | mode | worst E_S1 / bound | frames over the bound | "
          "worst MPJPE-PA, every sensor received [mm] | worst MPJPE-PA [mm] |\n"
          + "|---" * 8 + "|\n" + "".join("| " + " | ".join(r) + " |\n" for r in s1_rows))
    print(md)
    write_results(args.out, md)


if __name__ == "__main__":
    main()
