"""Picking the recorded subject out of multi-person OpenPose detections, consistently over time.

Per frame, each candidate scores the fraction of its confident keypoints that fall inside the
person mask, minus a temporal term: the mean distance of its keypoints to the previous choice,
relative to the image diagonal. The best candidate is kept; frames with no candidate get zeros.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass
class SubjectKeypoints:
    """``keypoints`` (T, 25, 3) (x, y, confidence; zeros where none), ``choices``: frames with
    more than one candidate, ``empty``: frames with none."""

    keypoints: np.ndarray
    choices: int
    empty: int


def _inside_fraction(kp: np.ndarray, mask: np.ndarray, min_conf: float) -> float:
    ok = kp[:, 2] >= min_conf
    if not ok.any():
        return 0.0
    h, w = mask.shape
    x = np.clip(np.round(kp[ok, 0]).astype(int), 0, w - 1)
    y = np.clip(np.round(kp[ok, 1]).astype(int), 0, h - 1)
    return float(mask[y, x].mean())


def select_subject(frames: list[list[np.ndarray]], mask_of: Callable[[int], np.ndarray],
                   continuity_weight: float = 2.0, min_conf: float = 0.3) -> SubjectKeypoints:
    """Choose one (25, 3) detection per frame; ``mask_of(i)`` gives frame i's person mask (bool)."""
    T = len(frames)
    out = np.zeros((T, 25, 3))
    prev = None
    choices = empty = 0
    for i, people in enumerate(frames):
        if not people:
            empty += 1
            continue
        if len(people) > 1:
            choices += 1
            mask = mask_of(i)
            diag = float(np.hypot(*mask.shape))
            scores = []
            for kp in people:
                score = _inside_fraction(kp, mask, min_conf)
                if prev is not None:
                    both = (kp[:, 2] >= min_conf) & (prev[:, 2] >= min_conf)
                    if both.any():
                        score -= (
                            continuity_weight
                            * float(np.linalg.norm(kp[both, :2] - prev[both, :2], axis=1).mean())
                            / diag
                        )
                scores.append(score)
            best = people[int(np.argmax(scores))]
        else:
            best = people[0]
        out[i] = best
        prev = best
    return SubjectKeypoints(out, choices, empty)
