"""Human ranges of motion of SMPL's hinge joints (knees, elbows), as anatomical angles.

An axis-angle component is not an anatomical angle: an elbow flexed 140° with the forearm turned
80° has the axis-angle (34°, -112°, 94°), so a box on the components refuses real poses. The
ranges here are on the joint coordinate system that biomechanics reports ranges in (Grood &
Suntay 1983 for the knee, the ISB recommendation of Wu et al. 2005 for the elbow): the joint's
rotation R (3, 3) in SMPL's joint frame, written in an anatomical basis A = [e1 e2 e3] as
Aᵀ R A = R_e1(flexion) R_e3(floating) R_e2(axial), where e1 is the flexion axis (positive =
flexion), e2 the distal segment's long axis pointing away from the joint, e3 = e1 × e2 the floating
axis (ab/adduction, varus/valgus). SMPL's rest pose (straight limbs, the T-pose) is zero.

The ranges, in degrees, with where they come from (see ``docs/checks.md``):

- knee flexion -10 … 165: normal hyperextension reaches about 10° (clinical ROM norms, e.g.
  Soucie et al. 2011); full squats and kneeling reach 155-165° of flexion (Hemmerich et al. 2006).
- knee varus/valgus ±(8 + 15): frontal laxity of the healthy knee (about ±8°) plus the axis
  allowance below.
- knee axial rotation ±(45 + 15): tibial rotation in flexion, external up to about 45°, internal
  about 30° (taken symmetric, since the sign of internal differs between the legs).
- elbow flexion -15 … 160: hyperextension up to about 15° (mostly in women), flexion 150° (AAOS)
  with a spread of about ±5° (Soucie et al. 2011).
- elbow floating ±(15 + 15): the carrying angle (10-15°, straight in SMPL's rest pose, so a fit
  carries it at the elbow) plus the axis allowance.
- elbow axial (forearm twist): not bounded. SMPL's zero twist is the T-pose's palm-down forearm,
  and a fit may place the upper arm's rotation at the shoulder or at the elbow, so the elbow's
  twist can take the forearm's whole arc (pronation 80° + supination 90°) on either side.

The axis allowance ``AXIS_ALLOWANCE_DEG`` (15°): SMPL's joint axes are the same for every person,
the person's are not (toe-out, tibial torsion, carrying angle), and a flexion about an axis
misaligned by α shows as off-axis angles of about α at 90° of flexion (kinematic crosstalk,
Piazza & Cavanagh 2000; :func:`crosstalk_deg` computes it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from emdb_core.body.skeleton import JOINT

AXIS_ALLOWANCE_DEG = 15.0
UNBOUNDED = (-180.0, 180.0)


@dataclass(frozen=True)
class JointRange:
    """One joint's anatomical basis ``axes`` (3, 3), columns e1 (flexion), e2 (long axis, distal),
    e3 = e1 × e2, in SMPL's joint frame; (lo, hi) ranges [deg] of flexion, floating and axial."""

    joint: str
    axes: np.ndarray
    flexion_deg: tuple[float, float]
    floating_deg: tuple[float, float]
    axial_deg: tuple[float, float]

    @property
    def index(self) -> int:
        """The joint's first column in a body pose (69,)."""
        return 3 * (JOINT[self.joint] - 1)

    @property
    def bounds_rad(self) -> np.ndarray:
        """(3, 2) lower and upper bounds [rad] of (flexion, floating, axial)."""
        return np.radians([self.flexion_deg, self.floating_deg, self.axial_deg])


def _basis(e1: tuple[float, float, float], e2: tuple[float, float, float]) -> np.ndarray:
    a, b = np.asarray(e1, float), np.asarray(e2, float)
    return np.stack([a, b, np.cross(a, b)], axis=1)


_KNEE = dict(flexion_deg=(-10.0, 165.0), floating_deg=(-8.0 - AXIS_ALLOWANCE_DEG, 8.0 + AXIS_ALLOWANCE_DEG),
             axial_deg=(-45.0 - AXIS_ALLOWANCE_DEG, 45.0 + AXIS_ALLOWANCE_DEG))
_ELBOW = dict(flexion_deg=(-15.0, 160.0), floating_deg=(-15.0 - AXIS_ALLOWANCE_DEG, 15.0 + AXIS_ALLOWANCE_DEG),
              axial_deg=UNBOUNDED)
# SMPL's rest frame: y up, x to the body's left, z forward. Legs hang along -y and flex about +x;
# the left arm points along +x and flexes forward about -y, the right one along -x about +y.
JOINT_RANGES: tuple[JointRange, ...] = (
    JointRange("left_knee", _basis((1, 0, 0), (0, -1, 0)), **_KNEE),
    JointRange("right_knee", _basis((1, 0, 0), (0, -1, 0)), **_KNEE),
    JointRange("left_elbow", _basis((0, -1, 0), (1, 0, 0)), **_ELBOW),
    JointRange("right_elbow", _basis((0, 1, 0), (-1, 0, 0)), **_ELBOW),
)


def anatomical_angles(R: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """(..., 3) flexion, floating and axial angles [rad] of joint rotations R (..., 3, 3) in the
    basis ``axes`` (3, 3): M = Aᵀ R A = R_x(flexion) R_z(floating) R_y(axial)."""
    M = axes.T @ R @ axes
    return np.stack([np.arctan2(M[..., 2, 1], M[..., 1, 1]), np.arcsin(np.clip(-M[..., 0, 1], -1.0, 1.0)),
                     np.arctan2(M[..., 0, 2], M[..., 0, 0])], axis=-1)


def from_anatomical(angles_rad: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Axis-angle (..., 3) in SMPL's joint frame of anatomical angles (..., 3) [rad] (the inverse
    of :func:`anatomical_angles`)."""
    M = Rotation.from_euler("XZY", np.reshape(angles_rad, (-1, 3))).as_matrix()
    return Rotation.from_matrix(axes @ M @ axes.T).as_rotvec().reshape(np.shape(angles_rad))


def excess_rad(poses_body: np.ndarray) -> np.ndarray:
    """(T, J, 3) how far each anatomical angle of each joint of :data:`JOINT_RANGES` lies outside
    its range [rad] (0 inside) for body poses (T, 69) axis-angle."""
    out = []
    for r in JOINT_RANGES:
        angles = anatomical_angles(Rotation.from_rotvec(poses_body[:, r.index:r.index + 3]).as_matrix(), r.axes)
        lo, hi = r.bounds_rad[:, 0], r.bounds_rad[:, 1]
        out.append(np.maximum(np.maximum(lo - angles, angles - hi), 0.0))
    return np.stack(out, axis=1)


def crosstalk_deg(flexion_deg: float, misalignment_deg: float) -> np.ndarray:
    """Anatomical angles [deg] read in SMPL's basis of a pure flexion about an axis turned by
    ``misalignment_deg`` about the long axis (the knee's toe-out) from SMPL's flexion axis."""
    T = Rotation.from_euler("y", misalignment_deg, degrees=True)
    R = (T * Rotation.from_euler("x", flexion_deg, degrees=True) * T.inv()).as_matrix()
    return np.degrees(anatomical_angles(R, np.eye(3)))
