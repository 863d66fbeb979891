"""Long sequences in chunks: overlapping frame ranges fitted independently (in parallel), then
merged with a linear cross-fade over each overlap (rotations through sign-aligned quaternions)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from emdb_core.body.sequence import SmplSequence
from emdb_core.geometry.rotations import aa_to_matrix, matrix_to_aa, matrix_to_quat_wxyz, quat_wxyz_to_matrix


def chunk_ranges(n_frames: int, chunk_frames: int, overlap: int) -> list[tuple[int, int]]:
    """Frame ranges [start, stop) covering ``n_frames``, at most ``chunk_frames`` long (unless one
    chunk is all), neighbours sharing at least ``overlap`` frames, lengths balanced."""
    if n_frames < 1:
        raise ValueError("no frames to split")
    if n_frames <= chunk_frames:
        return [(0, n_frames)]
    k = math.ceil((n_frames - overlap) / (chunk_frames - overlap))
    starts = np.round(np.linspace(0, n_frames - chunk_frames, k)).astype(int)
    return [(int(s), int(s) + chunk_frames) for s in starts]


def merge_chunks(parts: list[tuple[int, SmplSequence]], n_frames: int) -> SmplSequence:
    """One fit of ``n_frames`` from chunk fits (start frame, fit), cross-faded where they overlap.
    Per-frame energies are merged the same way; stats are summed."""
    parts = sorted(parts, key=lambda p: p[0])
    weight = np.zeros(n_frames)
    quat = np.zeros((n_frames, 24, 4))
    trans = np.zeros((n_frames, 3))
    energies: dict[str, np.ndarray] = {}
    stats: dict[str, float] = {}
    for k, (start, fit) in enumerate(parts):
        stop = start + fit.n_frames
        if stop > n_frames:
            raise ValueError(f"chunk [{start}, {stop}) exceeds the sequence's {n_frames} frames")
        w = np.ones(fit.n_frames)
        if k > 0:  # fade in over the overlap with the previous chunk
            prev_stop = parts[k - 1][0] + parts[k - 1][1].n_frames
            m = max(prev_stop - start, 0)
            w[:m] = (np.arange(m) + 1) / (m + 1)
        if k + 1 < len(parts):
            m = max(stop - parts[k + 1][0], 0)
            w[fit.n_frames - m:] = 1 - (np.arange(m) + 1) / (m + 1)
        q = matrix_to_quat_wxyz(aa_to_matrix(np.concatenate([fit.poses_root[:, None],
                                                             fit.poses_body.reshape(-1, 23, 3)], 1)))
        ref = quat[start:stop]
        flip = (np.einsum("tjc,tjc->tj", q, ref) < 0)[..., None]
        quat[start:stop] += w[:, None, None] * np.where(flip, -q, q)
        trans[start:stop] += w[:, None] * fit.trans
        for name, e in fit.energies.items():
            energies.setdefault(name, np.zeros(n_frames))[start:stop] += w * e
        for name, v in fit.stats.items():
            stats[name] = stats.get(name, 0.0) + v
        weight[start:stop] += w
    if (weight <= 0).any():
        raise ValueError(f"the chunks leave frames {np.nonzero(weight <= 0)[0][:10].tolist()} uncovered")
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    aa = matrix_to_aa(quat_wxyz_to_matrix(quat))
    first = parts[0][1]
    return replace(
        first,
        poses_root=aa[:, 0],
        poses_body=aa[:, 1:].reshape(n_frames, 69),
        trans=trans / weight[:, None],
        energies={k: v / weight for k, v in energies.items()},
        stats=stats,
    )
