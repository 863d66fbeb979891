"""Materialisation metadata shared by the asset modules: typed tables, pictures, fit overlays.

Pictures are files, not event-log entries: each full-size PNG is written under
``<output root>/pictures/<asset>/[<partition>/]<entry>-<sha256 prefix>.png`` (named by its content,
so every materialisation in the UI's history keeps pointing at the picture it drew, and an
unchanged picture is written once) and the metadata holds its path and a small inline JPEG
thumbnail. A full pass inlining every PNG would add of order a megabyte per sequence to the event
log, which every run and asset page of the UI reads (``benchmarks/results/event_log.md``)."""

from __future__ import annotations

import base64
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import dagster as dg
import numpy as np
import pandas as pd

from emdb_core.atomic import atomic_write_bytes
from emdb_core.body.model import BodyModel
from emdb_core.ingest import layout
from emdb_core.io.images import encode_image
from emdb_core.io.record3d import R3DReader
from emdb_core.render.overlay import fit_still

PICTURES_DIR = "pictures"
THUMBNAIL = "_thumbnail"  # suffix of a picture's inline entry; the entry itself is the file's path
# Wide enough to tell a plot's curves and a body's outline apart on an asset's page; JPEG at this size
# is a few kB, where the full PNGs are tens.
THUMBNAIL_PX = 256
THUMBNAIL_JPEG_QUALITY = 80
# Dagster's column types for pandas' dtype kinds (float, signed and unsigned int, bool); the rest are strings
COLUMN_TYPES = {"f": "float", "i": "int", "u": "int", "b": "bool"}


def table(frame: pd.DataFrame) -> dg.TableMetadataValue:
    """``frame`` as a typed table the UI sorts by any column: one column per field, typed by its
    dtype, a missing number (NaN) as an empty cell."""
    schema = dg.TableSchema(columns=[dg.TableColumn(str(c), COLUMN_TYPES.get(frame[c].dtype.kind, "string"))
                                     for c in frame.columns])
    return dg.MetadataValue.table([dg.TableRecord({str(k): _cell(v) for k, v in row.items()})
                                   for row in frame.to_dict("records")], schema)


def _cell(value: object) -> str | int | float | bool | None:
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and math.isnan(value):
        return None
    return value if isinstance(value, (bool, int, float)) or value is None else str(value)


@dataclass(frozen=True)
class Pictures:
    """The pictures of one materialisation: written under ``folder`` and entered in its metadata."""

    folder: Path

    @classmethod
    def of(cls, outputs: Path, asset: str, partition: str | None) -> Pictures:
        """The picture folder of ``asset`` (and ``partition``, if partitioned) under the output root."""
        folder = outputs / PICTURES_DIR / asset
        return cls(folder / partition if partition else folder)

    @classmethod
    def of_context(cls, outputs: Path, context: dg.AssetExecutionContext) -> Pictures:
        """The picture folder of the asset ``context`` materialises."""
        return cls.of(outputs, context.asset_key.to_user_string(),
                      context.partition_key if context.has_partition_key else None)

    def __call__(self, entry: str, png: bytes, alt: str) -> dict[str, dg.MetadataValue]:
        """Metadata ``entry`` (the PNG file's path) and ``entry_thumbnail`` (inline, ``alt`` its text)."""
        path = self.folder / f"{entry}-{hashlib.sha256(png).hexdigest()[:16]}.png"
        if not path.is_file():
            atomic_write_bytes(path, png)
        return {entry: dg.MetadataValue.path(str(path)), entry + THUMBNAIL: thumbnail(png, alt)}


def thumbnail(png: bytes, alt: str) -> dg.MetadataValue:
    """An inline JPEG of ``png`` at most :data:`THUMBNAIL_PX` on its longer side."""
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"picture {alt!r}: not a decodable PNG")
    scale = min(1.0, THUMBNAIL_PX / max(image.shape[:2]))
    small = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else image
    jpeg = encode_image(small[..., ::-1], ".jpg", THUMBNAIL_JPEG_QUALITY)
    return dg.MetadataValue.md(f"![{alt}](data:image/jpeg;base64,{base64.b64encode(jpeg).decode()})")


def overlay_png(seq_dir: Path, model: BodyModel, poses_root: np.ndarray, poses_body: np.ndarray, trans: np.ndarray,
                betas: np.ndarray, frame: int | None = None) -> tuple[bytes, str]:
    """A still of a world-frame fit (T frames of SMPL parameters) over the phone's RGB of the
    sequence folder ``seq_dir``: ``frame`` (default the middle one), mesh and joints; the PNG and
    its caption."""
    r3d = R3DReader(seq_dir / layout.PHONE_R3D)
    i = r3d.n_frames // 2 if frame is None else frame
    still = fit_still(
        r3d.rgb(i), model, poses_root[i], poses_body[i], trans[i], betas, r3d.T_cam_world()[i], r3d.meta.K
    )
    return encode_image(still), f"frame {i}: the fit's mesh and joints over the phone's RGB"
