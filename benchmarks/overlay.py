"""The release overlay at the phone's full resolution: seconds per frame of the body drawn over a
1440×1920 frame, rasterised at full resolution (the former path) against the reduced-resolution
raster with the upsampled layer (``emdb_core.render.overlay``), side by side in one run, and of
the H.264 encoding of the side-by-side release video.

The body: the embedded model, posed with ``--frames`` random body poses (0.25 rad per axis) 2.5 m in
front of a portrait camera whose focal length makes it about 1400 px tall. Prints a Markdown
table, also written to ``benchmarks/results/overlay.md``.

    .venv/bin/python benchmarks/overlay.py [--frames 20] [--width 1440] [--height 1920] [--out FILE]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from support.results import write_results

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.render.overlay import RASTER_PX, overlay_body, write_side_by_side_video

HERE = Path(__file__).resolve().parent


def posed_bodies(model: BodyModel, n: int) -> np.ndarray:
    """(n, V, 3) camera-frame vertices [m] (y down) of ``n`` random poses 2.5 m away."""
    rng = np.random.default_rng(0)
    out = numpy_forward(model, np.zeros((n, 3)), rng.normal(0, 0.25, (n, 69)), np.tile([0.0, 0.0, 2.5], (n, 1)))
    v = out["vertices"]
    v[..., 1] *= -1  # SMPL's y up to the camera's y down
    return v


def per_frame_seconds(fn, n: int) -> float:
    fn(0)  # warm up
    t = time.perf_counter()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - t) / n


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--width", type=int, default=1440)
    ap.add_argument("--height", type=int, default=1920)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "overlay.md")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    model = BodyModel("male")
    verts = posed_bodies(model, a.frames)
    W, H = a.width, a.height
    K = np.array([[0.75 * H, 0.0, (W - 1) / 2], [0.0, 0.75 * H, (H - 1) / 2], [0.0, 0.0, 1.0]])
    rgb = np.random.default_rng(1).integers(0, 255, (H, W, 3), dtype=np.uint8)
    full = per_frame_seconds(lambda i: overlay_body(rgb, verts[i], model.faces, K, raster_px=max(H, W)), a.frames)
    reduced = per_frame_seconds(lambda i: overlay_body(rgb, verts[i], model.faces, K), a.frames)
    drawn = [overlay_body(rgb, verts[i], model.faces, K) for i in range(a.frames)]
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        n = write_side_by_side_video(Path(tmp) / "video.mp4", ((rgb, d) for d in drawn), 30.0)
        encode = (time.perf_counter() - t) / n
    rows = [("overlay, every pixel rasterised at full resolution (former path)", full),
            (f"overlay, raster at {RASTER_PX} px long side, layer upsampled (release path)", reduced),
            ("H.264 encoding of the side-by-side frame (scaled to 960 rows)", encode)]
    table = "\n".join([f"Overlay at {W}×{H}, {a.frames} frames, 1 thread; ratio against the former path.", "",
                       "| step | s/frame | ratio |", "|---|---|---|"]
                      + [f"| {name} | {sec:.4f} | {full / sec:.1f}× |" for name, sec in rows])
    print(table)
    write_results(a.out, table)


if __name__ == "__main__":
    main()
