"""OpenPose BODY_25 keypoints from an SMPL-layout body.

Mapping (BODY_25 index: source): 0 nose: vertex 332; 1 neck: joint 12; 2/5 R/L shoulder: joints
17/16; 3/6 R/L elbow: 19/18; 4/7 R/L wrist: 21/20; 8 mid-hip: midpoint of joints 1 and 2;
9/12 R/L hip: 2/1; 10/13 R/L knee: 5/4; 11/14 R/L ankle: 8/7; 15/16 R/L eye: vertices 6260/2800;
17/18 R/L ear: 4071/583; 19/20/21 L big toe/small toe/heel: 3216/3226/3387; 22/23/24 R big toe/small
toe/heel: 6617/6624/6787. Joints are J_regressor joints; vertex ids are SMPL's (smplx's
``vertex_ids['smplh']``), which the procedural model keeps at the same landmarks.
"""

from __future__ import annotations

import numpy as np
import torch
from smplx.vertex_ids import vertex_ids

BODY25_NAMES = ("Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist", "MidHip",
                "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye", "REar", "LEar",
                "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel")
_V = vertex_ids["smplh"]
# (kind, index): kind 'j' joint, 'v' vertex, 'm' mid-hip
BODY25_SOURCES = (
    ("v", _V["nose"]), ("j", 12), ("j", 17), ("j", 19), ("j", 21), ("j", 16), ("j", 18), ("j", 20), ("m", 0),
    ("j", 2), ("j", 5), ("j", 8), ("j", 1), ("j", 4), ("j", 7), ("v", _V["reye"]), ("v", _V["leye"]),
    ("v", _V["rear"]), ("v", _V["lear"]), ("v", _V["LBigToe"]), ("v", _V["LSmallToe"]), ("v", _V["LHeel"]),
    ("v", _V["RBigToe"]), ("v", _V["RSmallToe"]), ("v", _V["RHeel"]),
)
BODY25_VERTEX_IDS = np.array([i for k, i in BODY25_SOURCES if k == "v"])


def body25_from_body(joints, vertices):
    """BODY_25 3D keypoints (..., 25, 3) from joints (..., 24, 3) and vertices (..., V, 3); numpy
    arrays or torch tensors."""
    return body25_from_landmarks(joints, vertices[..., BODY25_VERTEX_IDS, :])


def body25_from_landmarks(joints, landmarks):
    """BODY_25 keypoints from joints (..., 24, 3) and the landmark vertices (..., 10, 3) listed in
    :data:`BODY25_VERTEX_IDS` order (what a sparse forward of those ids gives)."""
    out = []
    k = 0
    for kind, idx in BODY25_SOURCES:
        if kind == "j":
            out.append(joints[..., idx, :])
        elif kind == "v":
            out.append(landmarks[..., k, :])
            k += 1
        else:
            out.append(0.5 * (joints[..., 1, :] + joints[..., 2, :]))
    if isinstance(joints, torch.Tensor):
        return torch.stack(out, dim=-2)
    return np.stack(out, axis=-2)
