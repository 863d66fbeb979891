"""A vectorised numpy z-buffer triangle rasteriser.

Camera convention: OpenCV (x right, y down, z forward); pixel centres at integer coordinates.
Triangles are rasterised by testing, for every triangle at once, the pixels of its bounding box
(boxes grouped by size so the arrays stay small); the nearest fragment per pixel wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emdb_core.geometry.camera import project


@dataclass
class Fragments:
    """Per-pixel rasterisation result of one view.

    ``face`` (H, W) int, -1 where empty; ``bary`` (H, W, 3) barycentric weights; ``depth`` (H, W)
    camera z in metres, +inf where empty."""

    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.face >= 0

    def interpolate(self, attr_v: np.ndarray, faces: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Interpolate per-vertex attributes (V, C) to pixels (H, W, C)."""
        out = np.full(self.face.shape + (attr_v.shape[1],), fill, dtype=np.float64)
        m = self.mask
        tri = attr_v[faces[self.face[m]]]  # (P, 3, C)
        out[m] = np.einsum("pk,pkc->pc", self.bary[m], tri)
        return out


def rasterize(p_cam: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int, height: int,
              near: float = 0.05, cull_backfaces: bool = True) -> Fragments:
    """Rasterise camera-frame vertices (V, 3) with triangle ``faces`` (F, 3) through intrinsics K."""
    z = p_cam[:, 2]
    uv = project(K, p_cam)
    tri_uv = uv[faces]  # (F, 3, 2)
    tri_z = z[faces]
    ok = (tri_z > near).all(axis=1)
    e1 = tri_uv[:, 1] - tri_uv[:, 0]
    e2 = tri_uv[:, 2] - tri_uv[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    # with y down, counter-clockwise (outward) faces have negative signed area in pixel space
    ok &= (area < 0) if cull_backfaces else (area != 0)
    lo = np.floor(tri_uv.min(axis=1) + 0.5).astype(np.int64)
    hi = np.floor(tri_uv.max(axis=1) + 0.5).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width - 1, height - 1])
    ok &= (hi >= lo).all(axis=1)
    idx = np.nonzero(ok)[0]
    size = (hi[idx] - lo[idx] + 1).max(axis=1)
    zbuf = np.full(height * width, np.inf)
    best_face = np.full(height * width, -1, dtype=np.int64)
    best_bary = np.zeros((height * width, 3))
    for s_lo, s_hi in _size_bins(size):
        sel = idx[(size > s_lo) & (size <= s_hi)]
        for chunk in np.array_split(sel, max(1, len(sel) * s_hi * s_hi // 2_000_000 + 1)):
            if len(chunk):
                _raster_chunk(chunk, s_hi, tri_uv, tri_z, area, lo, hi, width, zbuf, best_face, best_bary)
    return Fragments(best_face.reshape(height, width), best_bary.reshape(height, width, 3),
                     zbuf.reshape(height, width))


def _size_bins(size: np.ndarray) -> list[tuple[int, int]]:
    bins, lo = [], 0
    top = int(size.max()) if len(size) else 0
    s = 2
    while lo < top:
        bins.append((lo, s))
        lo, s = s, s * 2
    return bins


def _raster_chunk(chunk, s, tri_uv, tri_z, area, lo, hi, width, zbuf, best_face, best_bary) -> None:
    oy, ox = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
    px = lo[chunk, 0][:, None] + ox.ravel()[None]
    py = lo[chunk, 1][:, None] + oy.ravel()[None]
    inside = (px <= hi[chunk, 0][:, None]) & (py <= hi[chunk, 1][:, None])
    a, b, c = tri_uv[chunk, 0], tri_uv[chunk, 1], tri_uv[chunk, 2]
    inv = 1.0 / area[chunk][:, None]
    w0 = ((b[:, 0:1] - px) * (c[:, 1:2] - py) - (b[:, 1:2] - py) * (c[:, 0:1] - px)) * inv
    w1 = ((c[:, 0:1] - px) * (a[:, 1:2] - py) - (c[:, 1:2] - py) * (a[:, 0:1] - px)) * inv
    w2 = 1.0 - w0 - w1
    inside &= (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    # perspective-correct barycentrics
    zt = tri_z[chunk]
    q = np.stack([w0 / zt[:, 0:1], w1 / zt[:, 1:2], w2 / zt[:, 2:3]], axis=-1)
    with np.errstate(divide="ignore"):  # pixels outside a triangle: their depth is never used
        depth = 1.0 / q.sum(axis=-1)
    f_i, p_i = np.nonzero(inside)
    pix = py[f_i, p_i] * width + px[f_i, p_i]
    d = depth[f_i, p_i]
    order = np.lexsort((d, pix))
    pix, d, f_i, p_i = pix[order], d[order], f_i[order], p_i[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    pix, d, f_i, p_i = pix[first], d[first], f_i[first], p_i[first]
    win = d < zbuf[pix]
    pix, d, f_i, p_i = pix[win], d[win], f_i[win], p_i[win]
    zbuf[pix] = d
    best_face[pix] = chunk[f_i]
    best_bary[pix] = q[f_i, p_i] * d[:, None]
