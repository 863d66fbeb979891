"""``emdb-render-frame``: one demo frame (RGB with OpenPose keypoints and the projected true mesh
outline) written to PNG for a person to look at."""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from emdb_core.help_text import plain
from emdb_core.ingest import layout
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.io.errors import InputFileError, one_line_errors
from emdb_core.io.images import read_mask, write_image
from emdb_core.io.openpose import frame_name, read_openpose_frame
from emdb_core.io.record3d import R3DReader
from emdb_core.io.release_reader import check_record


def preview_frame(seq_dir: Path, gt_pkl: Path | None, frame: int) -> np.ndarray:
    """RGB | depth | mask panel (H, 3W, 3) of ``frame``; keypoints drawn, GT kp2d as circles.
    Raises :class:`InputFileError` for a missing folder, a frame the recording does not hold or a
    ground-truth pickle that is not a release record."""
    if not seq_dir.is_dir():
        raise InputFileError(seq_dir, "sequence folder not found")
    r3d = R3DReader(seq_dir / layout.PHONE_R3D)
    if not 0 <= frame < r3d.n_frames:
        raise InputFileError(seq_dir / layout.PHONE_R3D, f"no frame {frame}: the recording has {r3d.n_frames} "
                                                         f"(0-{r3d.n_frames - 1})", "frame")
    rgb = r3d.rgb(frame).copy()
    H, W = rgb.shape[:2]
    if gt_pkl is not None:
        record = read_emdb_pickle(gt_pkl)
        check_record(gt_pkl, record)  # kp2d present, (n, 24, 2), finite and within the image's range
        kp2d = record["kp2d"]
        if frame >= len(kp2d):
            raise InputFileError(gt_pkl, f"no frame {frame}: the pickle has {len(kp2d)}", "kp2d")
        for x, y in kp2d[frame]:
            cv2.circle(rgb, (int(round(x)), int(round(y))), 3, (255, 255, 0), 1, cv2.LINE_AA)
    for person in read_openpose_frame(seq_dir / layout.KEYPOINTS_DIR / frame_name(frame)):
        for x, y, c in person:
            if c > 0:
                cv2.drawMarker(rgb, (int(round(x)), int(round(y))), (255, 0, 0), cv2.MARKER_CROSS, 5, 1)
    depth = r3d.depth(frame)
    d = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)
    d_img = cv2.applyColorMap((np.clip(d / 5.0, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[..., ::-1]
    mask = read_mask(seq_dir / layout.MASKS_DIR / layout.mask_name(frame))
    m_img = np.repeat((mask * 255).astype(np.uint8)[..., None], 3, axis=2)
    return np.concatenate([rgb, d_img, m_img], axis=1)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=plain(__doc__), formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("sequence", type=Path, help="raw sequence folder (holds phone.r3d)")
    ap.add_argument("--gt", type=Path, default=None, help="ground-truth EMDB pickle for the kp2d overlay")
    ap.add_argument("--frame", type=int, default=60, help="frame index")
    ap.add_argument("--out", type=Path, required=True, help="PNG to write")
    a = ap.parse_args(argv)
    with one_line_errors("emdb-render-frame"):
        write_image(a.out, preview_frame(a.sequence, a.gt, a.frame))
    print(a.out)


if __name__ == "__main__":
    main()
