"""The browser viewer at EMDB's sequence length: the page's size per 1,000 frames, the time to
write it, to open it in Chromium and the frames it draws per second while playing.

Simulates a studio sequence of ``--seconds`` (default 60 s: 1,800 frames; EMDB's longest sequences
are about that) and one of :data:`SHORT_S`, makes a release folder of each in EMDB's layout (the
simulator's ground-truth pickle as the released record, the phone's frames as ``images/``), writes
its page with the truth beside it, then opens it in Debian's headless Chromium (WebGL drawn in
software: this machine has no GPU, so the frame rate is a floor) and plays it. The two pages'
sizes give the cost per frame apart from the fixed part (the script, the models). Writes
``benchmarks/results/viewer.md``.

    .venv/bin/python benchmarks/viewer.py [--seconds 60] [--work DIR] [--out FILE]
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from playwright.sync_api import sync_playwright
from support.results import REPO, write_results
from support.runs import scratch

from emdb_core.body.model import BodyModel
from emdb_core.io.record3d import R3DReader
from emdb_core.release.viewer import IMAGE_PX, write_viewer
from emdb_core.synthetic.simulate import SMALL_CAPTURE, SimConfig, simulate

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader"]
PLAY_SECONDS = 5.0
SHORT_S = 2.0  # the short sequence, for the page's fixed part
VIEWPORT = {"width": 1280, "height": 800}


def release_folder(work: Path, seconds: float) -> tuple[Path, Path]:
    """A release sequence folder (and its truth folder) of one simulated studio sequence."""
    sim = SimConfig(out=work / f"raw_{seconds:g}", gt_out=work / f"ground_truth_{seconds:g}",
                    **{**SMALL_CAPTURE, "subjects": 1, "sequences": 1, "seconds": seconds})
    for _ in simulate(sim):
        pass
    truth = next(sim.gt_out.glob("P0/*/"))
    folder = work / f"release_{seconds:g}" / "P0" / truth.name
    (folder / "images").mkdir(parents=True)
    shutil.copy(next(truth.glob("*_data.pkl")), folder)
    r3d = R3DReader(sim.out / "P0" / truth.name / "phone.r3d")
    for i in range(r3d.n_frames):
        (folder / "images" / f"{i:05d}.jpg").write_bytes(r3d.rgb_jpeg(i))
    return folder, truth


def open_and_play(page_path: Path) -> tuple[float, float, float, int]:
    """Seconds to the first drawn frame, frames drawn per second while playing, the drawing
    resolution the page settled at (its pixel ratio, 1: full) and the frames."""
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        page = browser.new_page(viewport=VIEWPORT)
        start = time.perf_counter()
        page.goto(page_path.as_uri())
        page.wait_for_function("window.viewerState && window.viewerState.ready", timeout=120_000)
        loaded = time.perf_counter() - start
        n = page.evaluate("viewerState.nFrames")
        before = page.evaluate("viewerState.framesShown")
        page.keyboard.press(" ")
        page.wait_for_timeout(PLAY_SECONDS * 1000)
        drawn = page.evaluate("viewerState.framesShown") - before
        ratio = page.evaluate("viewerState.pixelRatio")
        browser.close()
    return loaded, drawn / PLAY_SECONDS, ratio, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the long sequence")
    ap.add_argument("--work", type=Path, default=None, help="where the capture goes (removed after)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "viewer.md")
    args = ap.parse_args()
    rows = []
    with scratch(args.work, "viewer.") as work:
        for seconds in sorted({SHORT_S, args.seconds}):
            folder, truth = release_folder(work, seconds)
            start = time.perf_counter()
            page = write_viewer(folder, BodyModel, truth)
            written = time.perf_counter() - start
            loaded, fps, ratio, n = open_and_play(page)
            rows.append((n, page.stat().st_size, written, loaded, fps, ratio))
    table = "\n".join(f"| {n} | {size / 1e6:.1f} | {written:.1f} | {loaded:.2f} | {fps:.0f} | {ratio:.2f} |"
                      for n, size, written, loaded, fps, ratio in rows)
    (n0, s0, *_), (n1, s1, *_) = rows[0], rows[-1]
    per_frame = (s1 - s0) / max(n1 - n0, 1)
    write_results(args.out, f"""The viewer's page of one simulated studio sequence of {args.seconds:g} s (the release \
and its truth, two bodies; RGB frames embedded at {IMAGE_PX} px), written by `emdb_core.release.viewer`, opened from \
disk in Debian's headless Chromium at {VIEWPORT['width']}×{VIEWPORT['height']} (WebGL in software, SwiftShader: no \
GPU) and played for {PLAY_SECONDS:g} s: seconds from opening the file to the first frame drawn, frames drawn per \
second while playing, and the drawing resolution the page settled at (1: full).

| frames | page MB | s to write | s to open | frames drawn per s, playing | pixel ratio, playing |
|---|---|---|---|---|---|
{table}

Size: {per_frame * 1000 / 1e6:.1f} MB per 1,000 frames, over a fixed {(s0 - per_frame * n0) / 1e6:.1f} MB (the \
script with three.js, the two bodies' models).

Playback advances the sequence by the clock at its 30 fps whatever the drawing rate; a drawing rate below 30 \
skips frames of the sequence, one at or above shows each. While playing, the page lowers its drawing resolution \
(the pixel ratio, down to 0.5) until it draws at the capture's rate, and draws a paused frame at full resolution.
""")
    print(table)


if __name__ == "__main__":
    main()
