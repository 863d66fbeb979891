"""Stage 1 and stage 2, ``paper`` recipe against ``fast`` mode, on one simulated sequence.

Stage 1 runs each mode twice: with E_S1 from the compiled kernel (the default on the CPU) and
from torch autograd, the paper recipe's own evaluator and the speed-ups' reference. Stage 2's fast
mode runs with either evaluator too; its paper recipe (every iteration's closest triangles on the
dense mesh) is torch's only.

Simulates (once, cached) a capture with one subject and one studio sequence of ``--seconds``
(default 34 s = 1020 frames at 30 fps, paper noise), runs the pipeline's calibration and sync
assets on it, then fits stage 1 and stage 2 in both modes, each in its own process so the peak
memory (max RSS) is the mode's own, after a 2-frame warm-up fit in that process (the per-process
costs, such as the kernel's load of about 1 s, are ``dataset_scale.py``'s fixed costs);
``--frames N`` fits only the first N frames. Prints one
Markdown table and writes it to ``--out`` (default ``benchmarks/results/stage_fits.md``).

    .venv/bin/python benchmarks/stage_fits.py [--seconds 34] [--frames 0] [--threads 2] [--data DIR] [--out FILE]
        [--in-process]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import dagster as dg
import torch
from support.results import write_results

from emdb_assets.assets.calibration import em_source_offsets, skin_to_sensor_offsets, subject_shape
from emdb_assets.assets.sync import synced_streams
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.partitions import register
from emdb_assets.resources import CaptureRoots
from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import SmplSequence
from emdb_core.evaluation import metrics as M
from emdb_core.fitting.inputs import load_sequence_inputs
from emdb_core.fitting.stage1 import Stage1Config, fit_stage1
from emdb_core.fitting.stage2 import Stage2Config, fit_stage2
from emdb_core.io.artefacts import write_arrays
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.sensors.body_sensors import BodySensors
from emdb_core.synthetic.simulate import SMALL_CAPTURE, SimConfig, simulate

HERE = Path(__file__).resolve().parent
SEQ = "00_arm_rotations"


def prepare(data: Path, seconds: float, small: bool) -> Path:
    """Simulate and calibrate once (``small``: the studio and phone at the test suite's sizes);
    returns the output root holding the calibration and sync."""
    raw, outputs = data / "raw", data / "outputs"
    if not (data / ".complete").is_file():
        cfg = SimConfig(out=raw, gt_out=data / "ground_truth", subjects=1, sequences=1, seconds=seconds,
                        **(SMALL_CAPTURE if small else {}))
        for step in simulate(cfg):
            print(f"simulated {step}", flush=True)
        instance = dg.DagsterInstance.ephemeral()
        register(instance, raw)
        res = pipeline_resources(CaptureRoots(raw_root=str(raw), output_root=str(outputs)))
        assets = [em_source_offsets, subject_shape, skin_to_sensor_offsets, synced_streams]
        for selection, key in (([em_source_offsets], None),
                               ([subject_shape, skin_to_sensor_offsets, synced_streams], f"P0_{SEQ}")):
            assert dg.materialize(
                assets, selection=selection, partition_key=key, resources=res, instance=instance
            ).success
        (data / ".complete").touch()
    return outputs


def run_mode(args: tuple) -> dict:
    """One (stage, mode) in a fresh process: fit, evaluate, report its time and peak memory."""
    data, stage, mode, evaluator, threads, frames = args
    torch.set_num_threads(threads)
    out = data / "outputs" / "P0" / SEQ
    inputs = load_sequence_inputs(data / "raw" / "P0" / SEQ, out / "synced_streams.npz", out / "subject_shape.npz",
                                  out / "skin_to_sensor_offsets.npz")
    inputs = inputs.take(slice(0, frames or inputs.n_frames))
    gt = read_emdb_pickle(data / "ground_truth" / "P0" / SEQ / f"P0_{SEQ}_data.pkl")
    sensors = BodySensors(BodyModel(inputs.gender))
    s1 = SmplSequence.load(data / "stage1_fast.npz") if stage == 2 else None

    def run(frames: slice) -> SmplSequence:
        if stage == 1:
            return fit_stage1(sensors, inputs.take(frames), Stage1Config(mode=mode, compiled=evaluator == "compiled"))
        return fit_stage2(sensors, inputs.take(frames), s1.select(frames),
                          Stage2Config(mode=mode, compiled=evaluator == "compiled"))

    run(slice(0, 2))  # warm-up (imports, the kernel's load, first calls): s/frame is the cost per frame
    start = time.perf_counter()
    fit = run(slice(None))
    seconds = time.perf_counter() - start
    if stage == 1 and mode == "fast" and evaluator == "compiled":
        write_arrays(data / "stage1_fast.npz", fit.arrays())
    g = numpy_forward(sensors.model, *(gt["smpl"][k][:fit.n_frames] for k in ("poses_root", "poses_body", "trans")),
                      gt["smpl"]["betas"])
    p = numpy_forward(sensors.model, fit.poses_root, fit.poses_body, fit.trans, fit.betas)
    return {"stage": stage, "mode": mode, "evaluator": evaluator, "frames": fit.n_frames,
            "s_per_frame": seconds / fit.n_frames,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "objective": fit.objective,
            "evaluations": float(fit.stats["evaluations"]),
            "mpjpe_pa": float(M.mpjpe_pa_mm(p["joints"], g["joints"]).mean()),
            "mpjae_pa": float(M.mpjae_pa_deg(p["rot_global"], g["rot_global"], p["joints"], g["joints"]).mean()),
            "jitter": M.jitter_no_trans(p["joints"]), "gt_jitter": M.jitter_no_trans(g["joints"])}


def table(rows: list[dict], device: str) -> str:
    paper = {r["stage"]: r["s_per_frame"] for r in rows if r["mode"] == "paper" and r["evaluator"] == "autograd"}
    lines = [
        f"Stage fits on one simulated sequence ({rows[0]['frames']} frames, {device}); GT jitter "
        f"{rows[0]['gt_jitter']:.1f}; speed-up over the paper recipe with torch autograd",
        "",
        "| stage | mode | evaluator | s/frame | peak RSS MB | objective | evaluations per frame | MPJPE-PA mm | "
        "MPJAE-PA deg | jitter (no transl.) 10m/s³ | speed-up |",
        "|" + "---|" * 11,
    ]
    for r in rows:
        lines.append(
            f"| {r['stage']} | {r['mode']} | {r['evaluator']} | {r['s_per_frame']:.4f} | {r['peak_rss_mb']:.0f} | "
            f"{r['objective']:.4f} | "
            f"{r['evaluations']:.0f} | {r['mpjpe_pa']:.2f} | {r['mpjae_pa']:.2f} | {r['jitter']:.1f} | "
            f"{paper[r['stage']] / r['s_per_frame']:.1f}× |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=34.0, help="sequence length (34 s = 1020 frames)")
    ap.add_argument("--frames", type=int, default=0, help="fit the first N frames (0: all)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads per run")
    ap.add_argument("--small", action="store_true", help="the studio and phone at the test suite's sizes")
    ap.add_argument("--data", type=Path, default=HERE / ".cache" / "stage_fits", help="simulated capture (cached)")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "stage_fits.md")
    ap.add_argument("--in-process", action="store_true",
                    help="every row in this process (a quick check: peak RSS then is the largest so far)")
    args = ap.parse_args(argv)
    prepare(args.data, args.seconds, args.small)
    device = f"CPU, {args.threads} torch threads"
    rows = []
    ctx = mp.get_context("spawn")
    runs = [(1, m, e) for m in ("fast", "paper") for e in ("compiled", "autograd")]  # stage 2 from fast stage 1
    for stage, mode, evaluator in [*runs, (2, "fast", "compiled"), (2, "fast", "autograd"), (2, "paper", "autograd")]:
        row = (args.data, stage, mode, evaluator, args.threads, args.frames)
        if args.in_process:
            rows.append(run_mode(row))
            continue
        # an executor's workers leave when told to, where a Pool's exit would SIGTERM them: Dagster
        # maps SIGTERM to the SIGINT handler, which a background shell's children inherit as ignored
        with ProcessPoolExecutor(1, mp_context=ctx) as pool:
            rows.append(pool.submit(run_mode, row).result())
        print(f"stage {stage} {mode} ({evaluator}): {rows[-1]['s_per_frame']:.4f} s/frame", flush=True)
    text = table(rows, device)
    print(text)
    write_results(args.out, text)


if __name__ == "__main__":
    main()
