"""Where the 12 EM sensors and the EM source sit on the body (EM-POSE's placement).

An anchor is chosen geometrically on the shaped rest mesh, so the same rules work for real SMPL and
the procedural model: the surface vertex, among those whose whole one-ring (the vertices of the
faces around it) is skinned mostly to the named body parts, closest to a point ``reach`` metres
from a reference point on the skeleton in a given direction. The helper vertex is the anchor's mesh
neighbour best aligned with the tangent direction.

The one-ring rule is physical: a sensor is a rigid box of about 3 cm strapped on one segment, so the
skin patch that sets its orientation (the anchor's faces and the helper) lies on that segment. An
anchor beside a seam of the skinning, say a shoulder anchor whose neighbour moves with the head,
gives a frame that turns with the other bone: in a jog, the head's motion turned such a "shoulder"
frame by 120° while the collar turned 5°, which no strapped sensor does.
Directions are in SMPL's rest frame (y up, facing +z, body's left = +x).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emdb_core.body.skeleton import JOINT


@dataclass(frozen=True)
class SensorRule:
    name: str
    parts: tuple[str, ...]
    ref: tuple[tuple[str, float], ...]  # weighted joints giving the reference point
    direction: tuple[float, float, float]
    tangent: tuple[float, float, float]


def _lr(side: str, base: str) -> str:
    return f"{side}_{base}"


def _rules() -> list[SensorRule]:
    rules = [
        SensorRule("back", ("spine3", "spine2"), (("spine3", 0.6), ("spine2", 0.4)), (0, 0, -1), (0, 1, 0)),
        SensorRule("head", ("head",), (("head", 1.0),), (0, 0.45, -1), (0, 1, 0)),
    ]
    for side, sx in (("left", 1.0), ("right", -1.0)):
        rules += [
            SensorRule(f"{side}_wrist", (_lr(side, "elbow"),), ((_lr(side, "elbow"), 0.2), (_lr(side, "wrist"), 0.8)),
                       (0, 1, 0), (sx, 0, 0)),
            SensorRule(f"{side}_upper_arm", (_lr(side, "shoulder"),),
                       ((_lr(side, "shoulder"), 0.5), (_lr(side, "elbow"), 0.5)), (0, 1, -0.2), (sx, 0, 0)),
            SensorRule(f"{side}_shoulder", (_lr(side, "collar"),),
                       ((_lr(side, "collar"), 0.6), (_lr(side, "shoulder"), 0.4)), (0, 0.6, -1), (sx, 0, 0)),
            SensorRule(f"{side}_upper_leg", (_lr(side, "hip"),), ((_lr(side, "hip"), 0.5), (_lr(side, "knee"), 0.5)),
                       (sx, 0, 0.8), (0, -1, 0)),
            SensorRule(f"{side}_lower_leg", (_lr(side, "knee"),), ((_lr(side, "knee"), 0.5), (_lr(side, "ankle"), 0.5)),
                       (0.5 * sx, 0, 1), (0, -1, 0)),
        ]
    order = ["back", "head"] + [f"{s}_{p}" for p in ("wrist", "upper_arm", "shoulder", "upper_leg", "lower_leg")
                                for s in ("left", "right")]
    by = {r.name: r for r in rules}
    return [by[n] for n in order]


SENSOR_RULES: tuple[SensorRule, ...] = tuple(_rules())
SENSOR_NAMES: tuple[str, ...] = tuple(r.name for r in SENSOR_RULES)
SOURCE_RULE = SensorRule("source", ("pelvis", "spine1"), (("pelvis", 0.55), ("spine1", 0.45)), (0, 0, -1), (0, 1, 0))


@dataclass(frozen=True)
class Anchor:
    """Vertex ids defining one anchor frame: ``anchor``, ``helper`` and the anchor's incident
    ``faces`` (n, 3) whose area-weighted normal is the frame's z axis."""

    name: str
    anchor: int
    helper: int
    faces: np.ndarray


def place_anchors(rest_vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, joints: np.ndarray,
                  rules: tuple[SensorRule, ...] = SENSOR_RULES, reach: float = 0.5) -> list[Anchor]:
    """Choose anchors for ``rules`` on a rest mesh (V, 3) with LBS ``weights`` (V, 24), joints (24, 3)."""
    dominant = np.argmax(weights, axis=1)
    out = []
    for rule in rules:
        part_ids = [JOINT[p] for p in rule.parts]
        on_parts = np.isin(dominant, part_ids)
        off_ring = np.zeros(len(rest_vertices), bool)
        off_ring[faces[~on_parts[faces].all(axis=1)].ravel()] = True
        cand = np.nonzero(on_parts & ~off_ring)[0]
        ref = sum(w * joints[JOINT[j]] for j, w in rule.ref)
        d = np.asarray(rule.direction, float)
        target = ref + reach * d / np.linalg.norm(d)
        anchor = int(cand[np.argmin(np.linalg.norm(rest_vertices[cand] - target, axis=1))])
        inc = faces[np.any(faces == anchor, axis=1)]
        nbrs = np.setdiff1d(np.unique(inc), [anchor])
        tdir = np.asarray(rule.tangent, float)
        rel = rest_vertices[nbrs] - rest_vertices[anchor]
        helper = int(nbrs[np.argmax(rel @ tdir / np.linalg.norm(rel, axis=1))])
        out.append(Anchor(rule.name, anchor, helper, inc.copy()))
    return out
