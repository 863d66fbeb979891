"""``emdb-simulate``: write a simulated raw capture root plus its hidden ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path

from tqdm import tqdm

from emdb_core.help_text import plain
from emdb_core.io.errors import one_line_errors
from emdb_core.synthetic.motion import ACTIVITIES
from emdb_core.synthetic.profiles import PROFILES
from emdb_core.synthetic.simulate import SimConfig, simulate


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must look like 320x240, got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"resolution {w}x{h} out of range")
    return w, h


def _override(text: str) -> tuple[str, float]:
    key, _, value = text.partition("=")
    return key, float(value)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=plain(__doc__), formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="raw capture root to write")
    ap.add_argument("--gt-out", type=Path, default=None, help="ground-truth root (default: OUT/../ground_truth)")
    ap.add_argument("--subjects", type=int, default=2, help="subjects to simulate")
    ap.add_argument("--sequences", type=int, default=2, help="per subject; the first is a studio (MVS) sequence")
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each sequence")
    ap.add_argument("--resolution", type=_resolution, default=(320, 240), help="phone RGB WIDTHxHEIGHT")
    ap.add_argument("--seed", type=int, default=0, help="random seed of the whole capture")
    ap.add_argument(
        "--profile",
        default="paper",
        choices=sorted(PROFILES),
        help="noise profile: paper (physical EM errors, model mismatch), white (the old white EM noise), clean",
    )
    ap.add_argument("--motion", type=Path, nargs="+", default=[], metavar="PATH",
                    help="recorded motion files or folders (AMASS .npz, EMDB .pkl): one sequence per file, its full "
                         "length after the 2.1 s preamble, instead of the procedural activities (--subjects, "
                         "--sequences and --seconds then do not apply)")
    ap.add_argument("--activities", nargs="+", default=[], choices=sorted(ACTIVITIES), metavar="ACTIVITY",
                    help="procedural activities to cycle through, subject by subject (default: the studio activities "
                         f"for studio sequences, the outdoor ones after; known: {', '.join(sorted(ACTIVITIES))})")
    ap.add_argument("--studio-sequences", type=int, default=1,
                    help="the first this many sequences of each subject are studio (MVS) sequences with ground truth")
    ap.add_argument("--studio-cameras", type=int, default=8, help="calibrated studio cameras around the stage")
    ap.add_argument("--studio-fps", type=float, default=10.0, help="frame rate of the 15 s Apriltag recordings")
    ap.add_argument("--calibration-fps", type=float, default=30.0, help="frame rate of the 3 s body calibration")
    ap.add_argument("--apriltag-seconds", type=float, default=15.0, help="length of the Apriltag recordings")
    ap.add_argument("--set", type=_override, action="append", default=[], metavar="PARAM=VALUE",
                    help="override a noise-profile parameter, e.g. --set em_rot_sigma_deg=3")
    a = ap.parse_args(argv)
    if a.subjects < 1 or a.sequences < 1 or a.seconds < 4.0:
        ap.error("need >= 1 subject, >= 1 sequence and >= 4 s (T-pose and clap come first)")
    cfg = SimConfig(
        out=a.out,
        gt_out=a.gt_out or a.out.parent / "ground_truth",
        subjects=a.subjects,
        sequences=a.sequences,
        seconds=a.seconds,
        activities=tuple(a.activities),
        width=a.resolution[0],
        height=a.resolution[1],
        seed=a.seed,
        profile=a.profile,
        studio_cameras=a.studio_cameras,
        studio_fps=a.studio_fps,
        calibration_fps=a.calibration_fps,
        apriltag_seconds=a.apriltag_seconds,
        studio_sequences=a.studio_sequences,
        motions=a.motion,
        overrides=dict(a.set),
    )
    with one_line_errors("emdb-simulate", ValueError):
        _ = cfg.noise  # validate profile, overrides and motion files before writing anything
        plan = cfg.plan()
    total = 1 + sum(1 + len(p.sequences) for p in plan)
    with tqdm(total=total, desc="simulating", unit="unit") as bar:
        for done in simulate(cfg):
            bar.set_postfix_str(done)
            bar.update()


if __name__ == "__main__":
    main()
