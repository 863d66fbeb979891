"""Stage 3 on one simulated studio sequence: seconds per frame, silhouette IoU, accuracy and
jitter of stage 2, stage 3 (after E_S3) and EMP (stage 3 smoothed) against the ground truth, and
where a step's time goes.

Simulates (once, cached under ``--data``) one subject with one studio sequence, materialises the
calibration, stages 1 and 2 (unless their artefacts are in the output folder already) and the stage 3
assets with the chosen preset on the chosen device,
scores them with ``sequence_evaluation``, then profiles ``--profile-epochs`` epochs of the first
chunk (torch.profiler, by the ``stage3.*`` labels of the code) and prints Markdown tables, also
written to ``benchmarks/results/stage3_{preset}_{device}.md``. On a GPU (the device machine):
``--preset full --device cuda``; on the CPU: ``--preset cpu --seconds 10`` (300 frames).

    .venv/bin/python benchmarks/stage3.py [--preset cpu] [--device cpu] [--seconds 2] [--width 320] [--epochs N]
        [--out FILE]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import dagster as dg
import numpy as np
import torch
from support.results import write_results

from emdb_assets.assets.calibration import em_source_offsets, skin_to_sensor_offsets, subject_shape
from emdb_assets.assets.evaluation import sequence_evaluation
from emdb_assets.assets.fitting.refinement import stage3_chain
from emdb_assets.assets.fitting.stages import stage1_fit, stage2_fits, stage2_smoothed
from emdb_assets.assets.sync import synced_streams
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.partitions import register
from emdb_assets.resources import BodyModelResource, CaptureRoots, Stage3Resource
from emdb_core.body.sequence import SmplSequence
from emdb_core.evaluation.results_table import from_table
from emdb_core.fitting.stage3.chunks import chunk_ranges
from emdb_core.fitting.stage3.config import Stage3Config
from emdb_core.fitting.stage3.optimise import STEP_LABEL, fit_chunk
from emdb_core.io.artefacts import read_arrays, read_table
from emdb_core.synthetic.simulate import SMALL_CAPTURE, SimConfig, simulate

HERE = Path(__file__).resolve().parent
KEY = "P0_00_arm_rotations"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=0, help="0: the preset's")
    ap.add_argument("--profile-epochs", type=int, default=2)
    ap.add_argument("--data", type=Path, default=None, help="default: data/bench_stage3_{seconds}s_{width}px")
    ap.add_argument("--out", type=Path, default=None, help="default: benchmarks/results/stage3_{preset}_{device}.md")
    a = ap.parse_args(argv)
    a.data = a.data or HERE.parent / "data" / f"bench_stage3_{a.seconds:g}s_{a.width}px"
    sim = SimConfig(out=a.data / "raw", gt_out=a.data / "ground_truth", subjects=1, sequences=1, seconds=a.seconds,
                    **dict(SMALL_CAPTURE, width=a.width, height=a.width * 3 // 4))
    if not (sim.out / ".complete").is_file():
        for step in simulate(sim):
            print(f"simulated {step}", flush=True)
        (sim.out / ".complete").touch()
    out = a.data / f"out_{a.preset}_{a.device}"
    instance = dg.DagsterInstance.ephemeral()
    register(instance, sim.out)
    resources = pipeline_resources(
        CaptureRoots(raw_root=str(sim.out), output_root=str(out), ground_truth_root=str(sim.gt_out)),
        BodyModelResource(device=a.device, torch_threads=a.threads),
        Stage3Resource(preset=a.preset, epochs=a.epochs),
    )
    upstream = [em_source_offsets, subject_shape, skin_to_sensor_offsets, synced_streams, stage1_fit, stage2_fits[0],
                stage2_smoothed]
    chain = stage3_chain()
    assets = upstream + chain + [sequence_evaluation]
    folder = out / "P0" / "00_arm_rotations"
    if not (out / "rig" / "em_source_offsets.npz").is_file():  # the upstream of stage 3, unless there already
        assert dg.materialize(assets, selection=upstream[:1], resources=resources, instance=instance).success
    todo = [a for a in upstream[1:] if not (folder / f"{a.key.path[-1]}.npz").is_file()]
    if todo:
        assert dg.materialize(assets, selection=todo, partition_key=KEY, resources=resources, instance=instance).success
    start = time.perf_counter()
    assert dg.materialize(assets, selection=chain, partition_key=KEY, resources=resources,
                          instance=instance).success
    wall = time.perf_counter() - start
    assert dg.materialize(assets, selection=[sequence_evaluation], partition_key=KEY, resources=resources,
                          instance=instance).success
    s3 = read_arrays(folder / "stage3_fit.npz")
    n = len(s3["trans"])
    acc = {
        m: r[0]
        for (p, m), r in from_table(read_table(folder / "sequence_evaluation.parquet")).items()
        if p == "accuracy"
    }
    lines = [
        f"Stage 3, preset `{a.preset}` on {a.device}: one simulated studio sequence, {n} frames at {a.width} px wide, "
        f"{int(s3['stat_steps'])} Adam steps in all chunks; wall time of the stage 3 assets {wall:.0f} s "
        f"({wall / n:.2f} s/frame, {wall / 60:.1f} min per sequence)"
        + (
            f"; peak GPU memory {torch.cuda.max_memory_allocated() / 2**30:.2f} GiB"
            if a.device.startswith("cuda")
            else ""
        ),
        "",
        "| silhouette vs person mask | mean IoU |",
        "|---|---|",
        *(
            f"| {name} | {s3[k].mean():.3f} |"
            for k, name in (
                ("iou_stage2", "stage 2 mesh"),
                ("iou_mesh", "stage 3 mesh"),
                ("iou_render", "stage 3 rendered human"),
            )
        ),
        "",
        "| fit | MPJPE-PA [mm] | MPJAE-PA [deg] | jitter, no transl. [10 m/s³] | jitter, with transl. [10 m/s³] |",
        "|---|---|---|---|---|",
    ]
    for name in ("stage2_fit", "stage2_smoothed", "stage3_fit", "emp_fit"):
        r = acc[name]
        lines.append(
            f"| {name} | {np.mean(r.per_frame['mpjpe_pa_mm']):.2f} | {np.mean(r.per_frame['mpjae_pa_deg']):.2f} "
            f"| {r.per_sequence['jitter_no_trans']:.1f} | {r.per_sequence['jitter_trans']:.1f} |"
        )
    stage3 = Stage3Resource(preset=a.preset, epochs=a.profile_epochs)
    cfg = stage3.config(a.device)
    start, stop = chunk_ranges(n, cfg.chunk_frames, cfg.chunk_overlap)[0]
    gender = str(read_arrays(folder / "subject_shape.npz")["gender"])
    model = BodyModelResource(device=a.device, torch_threads=a.threads).load(gender)
    lines += [
        "",
        *profile_table(
            model, SmplSequence.load(folder / "stage2_fit.npz"), sim.out / "P0" / "00_arm_rotations", start, stop, cfg
        ),
    ]
    table = "\n".join(lines)
    print(table)
    write_results(a.out or HERE / "results" / f"stage3_{a.preset}_{a.device}.md", table)


def profile_table(model, stage2: SmplSequence, seq_dir: Path, start: int, stop: int, cfg: Stage3Config) -> list[str]:
    """Markdown lines: per labelled part of an Adam step (``stage3.*``), its time per step, its
    share and its time per ray, over ``cfg.epochs`` epochs of frames [start, stop). Only events
    inside a step count (the evaluation renders after the last epoch are left out)."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        fit_chunk(model, stage2, seq_dir, start, stop, cfg.with_overrides(eval_frames=1))
    events = [e for e in prof.events() if e.name.startswith("stage3.")]
    steps = [e.time_range for e in events if e.name == STEP_LABEL]
    def inside(e):
        return any(r.start <= e.time_range.start and e.time_range.end <= r.end for r in steps)

    totals: dict[str, float] = {}
    for e in events:
        if e.name != STEP_LABEL and inside(e):
            totals[e.name] = totals.get(e.name, 0.0) + e.time_range.elapsed_us()
    step_us = sum(r.elapsed_us() for r in steps) / len(steps)
    rays = cfg.frames_per_batch * cfg.rays_per_frame
    lines = [f"Profile: {len(steps)} steps of {cfg.frames_per_batch} frames × {cfg.rays_per_frame} rays "
             f"({cfg.coarse_samples} coarse + {cfg.fine_samples} fine human samples, {cfg.inner_samples} + "
             f"{cfg.outer_samples} background samples per ray), {step_us / 1e3:.1f} ms per step, "
             f"{step_us / rays:.1f} µs per ray", "",
             "| part of a step | ms per step | share | µs per ray |", "|---|---|---|---|"]
    for name, us in sorted(totals.items(), key=lambda kv: -kv[1]):
        per_step = us / len(steps)
        lines.append(
            f"| {name[7:]} | {per_step / 1e3:.2f} | {100 * per_step / step_us:.0f} % | {per_step / rays:.2f} |"
        )
    rest = step_us - sum(totals.values()) / len(steps)
    lines.append(f"| other (losses, Python) | {rest / 1e3:.2f} | {100 * rest / step_us:.0f} % | {rest / rays:.2f} |")
    return lines


if __name__ == "__main__":
    main()
