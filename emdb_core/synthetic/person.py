"""The simulated person is not an SMPL body, and the simulated detector does not find SMPL's joints.

- **Body surface**: a person-specific offset ``h`` (V,) [m] of every vertex along its normal,
  smooth over the mesh (a :class:`~emdb_core.synthetic.smooth_field.SmoothField` over the rest-pose
  vertex positions, RMS ``body_surface_m``, length ``body_surface_length_m``): soft tissue and
  proportions 10 betas cannot express. The studio scan, the phone's renders and depth, and where the
  sensors sit on the skin all follow it.
- **Loose clothing** in the phone's views: shirt and trousers (every part but the bare ones and the
  shoes, see :data:`emdb_core.render.scene.BARE_PARTS`) stand off the skin by ``cloth_m`` on
  average, varying smoothly over the body and in time (time scale ``cloth_sway_s``). The minimal-
  clothing studio scan has none.
- **Detector keypoints** (BODY_25): OpenPose-style annotations are not SMPL's joints. Each keypoint
  is moved by the systematic offset of :data:`KEYPOINT_OFFSETS` (scaled by ``kp_offset_scale``) plus a
  per-subject variation (``kp_offset_sigma_m`` per axis), carried by an SMPL joint's rotation.
  Pixel noise, swaps and outliers are added in the image (``phone.write_keypoints``).

The ground truth stays the SMPL parameters that generated the motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emdb_core.body.openpose import body25_from_body
from emdb_core.geometry.mesh import vertex_normals
from emdb_core.render.scene import BARE_PARTS, FEET_PARTS
from emdb_core.synthetic.profiles import NoiseProfile
from emdb_core.synthetic.smooth_field import SmoothField

# BODY_25 index: (SMPL joint whose global rotation carries the offset, offset [m] in that joint's
# rest frame: x = the person's left, y = up, z = forward). Annotated shoulders sit on the acromion,
# above and outside SMPL's shoulder joint; annotated hips near the greater trochanter, above and
# outside SMPL's hip joints (so mid-hip is higher too); the neck keypoint between the shoulders,
# below SMPL's neck joint; knees on the kneecap, in front of the joint; elbows on the olecranon,
# behind it; ankles on the malleoli, outside. Face and foot keypoints are surface points already.
KEYPOINT_OFFSETS: dict[int, tuple[int, tuple[float, float, float]]] = {
    1: (9, (0.0, -0.04, 0.01)),
    2: (9, (-0.015, 0.03, 0.0)), 5: (9, (0.015, 0.03, 0.0)),
    3: (19, (0.0, 0.0, -0.015)), 6: (18, (0.0, 0.0, -0.015)),
    8: (0, (0.0, 0.05, 0.0)),
    9: (0, (-0.03, 0.05, 0.0)), 12: (0, (0.03, 0.05, 0.0)),
    10: (5, (0.0, 0.0, 0.02)), 13: (4, (0.0, 0.0, 0.02)),
    11: (8, (-0.01, 0.0, 0.0)), 14: (7, (0.01, 0.0, 0.0)),
}


@dataclass
class Person:
    """``surface_m`` (V,) [m] along the normals; ``cloth_on`` (V,) bool; ``cloth`` a field over
    (rest position / length, time / sway) of relative clothing thickness; ``kp_offsets`` (25, 3) [m]
    in the frames of ``kp_joints`` (25,) (-1: no offset)."""

    surface_m: np.ndarray
    rest_vertices: np.ndarray
    cloth_on: np.ndarray
    cloth: SmoothField
    kp_joints: np.ndarray
    kp_offsets: np.ndarray
    noise: NoiseProfile

    @classmethod
    def draw(cls, rest_vertices: np.ndarray, lbs_weights: np.ndarray, noise: NoiseProfile,
             rng: np.random.Generator) -> Person:
        """One person on the subject's rest mesh ``rest_vertices`` (V, 3) [m] with SMPL skinning
        weights ``lbs_weights`` (V, 24)."""
        surface = SmoothField.draw(rng, 3, 1, noise.body_surface_length_m, 1.0)(rest_vertices)[:, 0]
        part = np.argmax(lbs_weights, axis=1)
        cloth_on = ~np.isin(part, BARE_PARTS + FEET_PARTS)
        joints = np.full(25, -1)
        offsets = rng.normal(0, noise.kp_offset_sigma_m, (25, 3))
        for k, (j, off) in KEYPOINT_OFFSETS.items():
            joints[k] = j
            offsets[k] += noise.kp_offset_scale * np.asarray(off)
        offsets[joints < 0] = 0.0
        return cls(noise.body_surface_m * surface, rest_vertices, cloth_on, SmoothField.draw(rng, 4, 1, 1.0, 0.5),
                   joints, offsets, noise)

    def skin(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """The person's skin (V, 3) for one posed SMPL mesh ``vertices`` (V, 3)."""
        return vertices + vertex_normals(vertices, faces) * self.surface_m[:, None]

    def clothed(self, vertices: np.ndarray, faces: np.ndarray, t_s: float) -> np.ndarray:
        """The dressed person (V, 3) at time ``t_s`` [s]: skin plus loose clothing."""
        n = vertex_normals(vertices, faces)
        x = np.concatenate([self.rest_vertices / self.noise.body_surface_length_m,
                            np.full((len(vertices), 1), t_s / self.noise.cloth_sway_s)], axis=1)
        cloth = self.noise.cloth_m * np.clip(1.0 + self.cloth(x)[:, 0], 0.2, None) * self.cloth_on
        return vertices + n * (self.surface_m + cloth)[:, None]

    def keypoints(self, joints: np.ndarray, vertices: np.ndarray, rot_global: np.ndarray) -> np.ndarray:
        """Where a detector's BODY_25 keypoints (T, 25, 3) lie for posed bodies (joints (T, 24, 3),
        vertices (T, V, 3), global joint rotations (T, 24, 3, 3))."""
        kp = body25_from_body(joints, vertices)
        on = self.kp_joints >= 0
        R = rot_global[:, self.kp_joints[on]]
        kp[:, on] += np.einsum("tkij,kj->tki", R, self.kp_offsets[on])
        return kp
