"""The embedded procedural body model, written in SMPL's file layout.

SMPL is licensed and cannot ship with the project. This module builds, deterministically, a body
model with SMPL's structure: a closed genus-0 mesh of exactly 6890 vertices and 13776 faces in a
T-pose (y up, facing +z, the body's left on +x, pelvis at the origin), SMPL's 24-joint tree,
a sparse non-negative ``J_regressor``, LBS ``weights``, 10 linear ``shapedirs`` with named effects
(:data:`SHAPE_DIRECTIONS`) and ``posedirs`` (volume-keeping bulges at bent joints). Landmark
vertices sit at SMPL's indices (nose 332, heels 3387/6787, ...) so code that uses SMPL vertex ids
works on both. Results computed with it are *not* SMPL results.

Construction: a smooth union of capsules/ellipsoids (a signed-distance field) -> marching cubes ->
quadric decimation -> edge splits to the exact vertex count.
"""

from __future__ import annotations

import fast_simplification
import numpy as np
import scipy.optimize
from skimage.measure import marching_cubes
from smplx.vertex_ids import vertex_ids as SMPLX_VERTEX_IDS

from emdb_core.body.skeleton import JOINT, NUM_JOINTS, PARENTS, children
from emdb_core.geometry.mesh import vertex_normals

GENERATOR_VERSION = 1
NUM_VERTICES = 6890
NUM_FACES = 13776
NUM_BETAS = 10

# Rest joints (metres, feet on y = 0 before the pelvis is moved to the origin). Left side; the right
# side mirrors x.
_LEFT_JOINTS = {
    "pelvis": (0.0, 0.95, 0.0), "left_hip": (0.085, 0.88, 0.0), "spine1": (0.0, 1.06, -0.01),
    "left_knee": (0.105, 0.50, 0.01), "spine2": (0.0, 1.19, -0.015), "left_ankle": (0.115, 0.085, -0.025),
    "spine3": (0.0, 1.31, -0.01), "left_foot": (0.12, 0.025, 0.10), "neck": (0.0, 1.50, -0.015),
    "left_collar": (0.07, 1.43, -0.005), "head": (0.0, 1.585, 0.01), "left_shoulder": (0.185, 1.44, -0.015),
    "left_elbow": (0.45, 1.44, -0.025), "left_wrist": (0.70, 1.44, -0.015), "left_hand": (0.79, 1.44, -0.01),
}
# Bone segments (start joint -> end point) whose nearest surface gets the joint's skinning weight.
_TIPS = {"head": (0.0, 1.74, 0.01), "left_hand": (0.88, 1.44, -0.005), "left_foot": (0.125, 0.025, 0.19)}
# Shape directions: (name, per-unit effect). Units are about one population standard deviation.
SHAPE_DIRECTIONS = (
    "stature", "girth", "leg_length", "torso_length", "arm_length",
    "shoulder_width", "hip_width", "torso_depth", "leg_girth", "head_size",
)
GENDER_BETAS = {
    "neutral": np.zeros(NUM_BETAS),
    "male": np.array([0.7, 0.2, 0.0, 0.1, 0.2, 1.0, -0.7, 0.2, 0.0, 0.1]),
    "female": np.array([-0.8, -0.3, 0.1, -0.1, -0.2, -0.9, 1.0, -0.2, 0.3, -0.2]),
}


def _mirror(p: tuple[float, float, float]) -> np.ndarray:
    return np.array([-p[0], p[1], p[2]])


def rest_skeleton() -> np.ndarray:
    """Designed rest joints (24, 3) in metres, feet on y = 0."""
    J = np.zeros((NUM_JOINTS, 3))
    for name, p in _LEFT_JOINTS.items():
        J[JOINT[name]] = p
        if name.startswith("left_"):
            J[JOINT["right_" + name[5:]]] = _mirror(p)
    return J


def _bone_segments(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Segment (start, end) for every joint's bone, (24, 3) each."""
    start = J.copy()
    end = np.zeros_like(J)
    for j in range(NUM_JOINTS):
        kids = children(j)
        name = [n for n, i in JOINT.items() if i == j][0]
        if name == "pelvis":
            start[j], end[j] = J[JOINT["right_hip"]], J[JOINT["left_hip"]]
        elif name == "spine3":
            end[j] = J[JOINT["neck"]]
        elif kids:
            end[j] = J[kids[0]]
        else:
            key = name if name in _TIPS else "left_" + name.split("_", 1)[1]
            tip = np.array(_TIPS[key])
            end[j] = tip if name == key else _mirror(tuple(tip))
    return start, end


# --- signed distance field -------------------------------------------------------------------

def _sd_round_cone(p: np.ndarray, a: np.ndarray, b: np.ndarray, ra: float, rb: float) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1) - (ra + (rb - ra) * t)


def _sd_ellipsoid(p: np.ndarray, c: np.ndarray, r: np.ndarray) -> np.ndarray:
    q = (p - c) / r
    k0 = np.linalg.norm(q, axis=1)
    k1 = np.linalg.norm(q / r, axis=1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def _primitives(J: np.ndarray) -> list[tuple[str, tuple]]:
    """Body primitives as ('cone', a, b, ra, rb) or ('ell', centre, radii); left limbs mirrored."""
    P: list[tuple[str, tuple]] = [
        ("ell", ((0.0, 0.93, -0.005), (0.15, 0.13, 0.105))),
        ("ell", ((0.0, 0.88, -0.045), (0.125, 0.09, 0.08))),
        ("ell", ((0.0, 1.10, 0.0), (0.13, 0.17, 0.095))),
        ("ell", ((0.0, 1.27, 0.005), (0.15, 0.16, 0.105))),
        ("ell", ((0.0, 1.39, -0.01), (0.175, 0.07, 0.08))),
        ("cone", ((0.0, 1.40, -0.01), (0.0, 1.57, 0.0), 0.058, 0.05)),
        ("ell", ((0.0, 1.645, 0.012), (0.078, 0.108, 0.094))),
        ("ell", ((0.0, 1.628, 0.098), (0.016, 0.026, 0.022))),
    ]
    left = [
        ("ell", ((0.078, 1.64, 0.0), (0.014, 0.03, 0.022))),
        ("cone", (J[JOINT["left_collar"]], J[JOINT["left_shoulder"]], 0.06, 0.055)),
        ("cone", (J[JOINT["left_shoulder"]], J[JOINT["left_elbow"]], 0.052, 0.04)),
        ("cone", (J[JOINT["left_elbow"]], J[JOINT["left_wrist"]], 0.04, 0.028)),
        ("ell", ((0.775, 1.44, -0.012), (0.065, 0.02, 0.044))),
        ("cone", ((0.725, 1.437, 0.02), (0.775, 1.432, 0.06), 0.012, 0.01)),
        ("cone", (J[JOINT["left_hip"]], J[JOINT["left_knee"]], 0.09, 0.056)),
        ("cone", (J[JOINT["left_knee"]], J[JOINT["left_ankle"]], 0.055, 0.034)),
        ("cone", ((0.115, 0.045, -0.055), (0.125, 0.035, 0.17), 0.042, 0.033)),
    ]
    for kind, args in left:
        P.append((kind, args))
        if kind == "ell":
            P.append((kind, (_mirror(args[0]), args[1])))
        else:
            P.append((kind, (_mirror(tuple(args[0])), _mirror(tuple(args[1])), args[2], args[3])))
    return P


_TORSO_PRIMITIVES = 5


def _body_sdf(points: np.ndarray, J: np.ndarray, k_torso: float = 0.08, k: float = 0.025) -> np.ndarray:
    """Smooth-union SDF of the body primitives at ``points`` (N, 3): the torso pieces blend widely,
    limbs, head, hands and feet narrowly."""
    d = None
    for i, (kind, args) in enumerate(_primitives(J)):
        if kind == "ell":
            di = _sd_ellipsoid(points, np.asarray(args[0]), np.asarray(args[1]))
        else:
            di = _sd_round_cone(points, np.asarray(args[0], float), np.asarray(args[1], float), args[2], args[3])
        if d is None:
            d = di
        else:
            kk = k_torso if i < _TORSO_PRIMITIVES else k
            h = np.clip(0.5 + 0.5 * (di - d) / kk, 0.0, 1.0)
            d = di * (1 - h) + d * h - kk * h * (1 - h)
    return d


# --- mesh ------------------------------------------------------------------------------------

def _surface_mesh(J: np.ndarray, voxel: float = 0.007) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([-0.95, -0.05, -0.2])
    hi = np.array([0.95, 1.82, 0.28])
    axes = [np.arange(lo[i], hi[i] + voxel, voxel) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    sdf = np.concatenate([_body_sdf(chunk, J) for chunk in np.array_split(grid, 16)])
    verts, faces, _, _ = marching_cubes(sdf.reshape([len(a) for a in axes]), 0.0, spacing=(voxel,) * 3)
    verts += lo
    verts, faces = fast_simplification.simplify(verts, faces, target_count=NUM_FACES - 300)
    return _split_to_count(np.asarray(verts), np.asarray(faces, dtype=np.int64), NUM_VERTICES)


def _split_to_count(v: np.ndarray, f: np.ndarray, n_target: int) -> tuple[np.ndarray, np.ndarray]:
    """Split the longest edges (midpoint insertion, keeps a closed manifold) until ``n_target``."""
    v, f = [tuple(x) for x in v], [list(x) for x in f]
    while len(v) < n_target:
        directed = {}
        for fi, (a, b, c) in enumerate(f):
            directed[(a, b)], directed[(b, c)], directed[(c, a)] = fi, fi, fi
        edges = sorted(((a, b) for a, b in directed if a < b), key=lambda e: -np.linalg.norm(
            np.subtract(v[e[0]], v[e[1]])))
        touched: set[int] = set()
        for a, b in edges:
            if len(v) >= n_target:
                break
            fa, fb = directed[(a, b)], directed[(b, a)]
            if fa in touched or fb in touched:
                continue
            touched.update((fa, fb))
            m = len(v)
            v.append(tuple(0.5 * (np.asarray(v[a]) + np.asarray(v[b]))))
            c = next(x for x in f[fa] if x not in (a, b))
            d = next(x for x in f[fb] if x not in (a, b))
            f[fa], f[fb] = [a, m, c], [b, m, d]
            f += [[m, b, c], [m, a, d]]
    return np.asarray(v), np.asarray(f, dtype=np.int64)


def _landmark_targets(J: np.ndarray) -> dict[int, np.ndarray]:
    """SMPL vertex index -> rest position of the landmark our mesh should place there."""
    ids = SMPLX_VERTEX_IDS["smplh"]
    la, ra = J[JOINT["left_ankle"]], J[JOINT["right_ankle"]]
    points = {
        "nose": (0.0, 1.628, 0.13), "leye": (0.035, 1.67, 0.12), "reye": (-0.035, 1.67, 0.12),
        "lear": (0.1, 1.64, 0.0), "rear": (-0.1, 1.64, 0.0),
        "LBigToe": (la[0] - 0.02, 0.03, 0.21), "LSmallToe": (la[0] + 0.04, 0.02, 0.18),
        "LHeel": (la[0], 0.02, -0.11),
        "RBigToe": (ra[0] + 0.02, 0.03, 0.21), "RSmallToe": (ra[0] - 0.04, 0.02, 0.18),
        "RHeel": (ra[0], 0.02, -0.11),
    }
    return {ids[name]: np.asarray(p) for name, p in points.items()}


def _reorder_landmarks(v: np.ndarray, f: np.ndarray, targets: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Permute vertices so that the vertex nearest each landmark sits at the landmark's SMPL index."""
    new_of_old = -np.ones(len(v), dtype=np.int64)
    taken = set()
    for new_idx, p in targets.items():
        d = np.linalg.norm(v - p, axis=1)
        d[list(taken)] = np.inf
        old = int(np.argmin(d))
        taken.add(old)
        new_of_old[old] = new_idx
    free_new = np.setdiff1d(np.arange(len(v)), list(targets))
    new_of_old[new_of_old < 0] = free_new
    v_new = np.empty_like(v)
    v_new[new_of_old] = v
    return v_new, new_of_old[f]


# --- rigging ---------------------------------------------------------------------------------

def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1), t


def _skinning_weights(v: np.ndarray, J: np.ndarray, sigma: float = 0.018) -> np.ndarray:
    """LBS weights (V, 24): soft assignment to nearby bone surfaces, limited to the nearest bone's
    parent and children so that weights never leak across limbs."""
    start, end = _bone_segments(J)
    radius = np.array([0.13, 0.085, 0.085, 0.13, 0.055, 0.055, 0.13, 0.04, 0.04, 0.14, 0.035, 0.035,
                       0.055, 0.06, 0.06, 0.09, 0.048, 0.048, 0.035, 0.035, 0.03, 0.03, 0.02, 0.02])
    e = np.stack([_segment_distance(v, start[j], end[j])[0] - radius[j] for j in range(NUM_JOINTS)], axis=1)
    nearest = np.argmin(e, axis=1)
    allowed = np.zeros((NUM_JOINTS, NUM_JOINTS), bool)
    for j in range(NUM_JOINTS):
        allowed[j, j] = True
        if PARENTS[j] >= 0:
            allowed[j, PARENTS[j]] = True
        allowed[j, children(j)] = True
    w = np.exp(-(e - e.min(axis=1, keepdims=True)) / sigma) * allowed[nearest]
    w[w < 1e-3] = 0.0
    return w / w.sum(axis=1, keepdims=True)


def _joint_regressor(v: np.ndarray, J: np.ndarray, per_octant: int = 8, ridge: float = 0.002) -> np.ndarray:
    """Sparse non-negative regressor (24, V) whose output on the rest mesh is ``J`` (sub-mm): a
    ridge-regularised NNLS over the ``per_octant`` nearest vertices in each octant around the joint
    (so the candidates surround it), weights below 1e-3 dropped."""
    R = np.zeros((NUM_JOINTS, len(v)))
    for j in range(NUM_JOINTS):
        rel = v - J[j]
        dist = np.linalg.norm(rel, axis=1)
        octant = (rel > 0) @ np.array([1, 2, 4])
        idx = np.concatenate([np.nonzero(octant == o)[0][np.argsort(dist[octant == o])[:per_octant]]
                              for o in range(8)])
        k = len(idx)
        A = np.vstack([100.0 * v[idx].T, 100.0 * np.ones((1, k)), ridge * np.eye(k)])
        b = np.concatenate([100.0 * J[j], [100.0], np.zeros(k)])
        w, _ = scipy.optimize.nnls(A, b)
        w[w < 1e-3] = 0.0
        R[j, idx] = w / w.sum()
    return R


def _deformed(v: np.ndarray, W: np.ndarray, J: np.ndarray, length: np.ndarray,
              girth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Template vertices and joints after scaling bone ``length`` (24,) and ``girth`` (24, 3)."""
    start, end = _bone_segments(J)
    J_new = J.copy()
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        J_new[j] = J_new[p] + (J[j] - J[p]) * length[p]
    out = np.zeros_like(v)
    for j in range(NUM_JOINTS):
        if not W[:, j].any():
            continue
        d = end[j] - start[j]
        L = np.linalg.norm(d)
        d = d / L
        rel = v - J[j]
        a = rel @ d
        r = rel - a[:, None] * d
        out += W[:, j:j + 1] * (J_new[j] + (a * length[j])[:, None] * d + r * girth[j])
    return out, J_new


def _shape_factors() -> list[tuple[np.ndarray, np.ndarray]]:
    """Per shape direction: bone length factors (24,) and girth factors (24, 3) at beta = +1."""
    legs = [JOINT[n] for n in ("left_hip", "right_hip", "left_knee", "right_knee")]
    leg_all = legs + [JOINT[n] for n in ("left_ankle", "right_ankle", "left_foot", "right_foot")]
    spine = [JOINT[n] for n in ("spine1", "spine2", "spine3", "neck")]
    torso = [JOINT[n] for n in ("pelvis", "spine1", "spine2", "spine3")]
    arms = [JOINT[n] for n in ("left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist",
                               "right_wrist", "left_hand", "right_hand")]
    collars = [JOINT["left_collar"], JOINT["right_collar"]]
    head = [JOINT["head"]]
    out = []
    for name in SHAPE_DIRECTIONS:
        length = np.ones(NUM_JOINTS)
        girth = np.ones((NUM_JOINTS, 3))
        if name == "stature":
            length *= 1.045
            girth *= 1.015
        elif name == "girth":
            girth *= 1.07
            girth[torso] *= np.array([1.05, 1.0, 1.07])
        elif name == "leg_length":
            length[leg_all] *= 1.06
        elif name == "torso_length":
            length[spine] *= 1.06
            length[JOINT["pelvis"]] = 1.0
        elif name == "arm_length":
            length[arms] *= 1.06
        elif name == "shoulder_width":
            length[collars] *= 1.15
            girth[[JOINT["spine3"]]] *= np.array([1.05, 1.0, 1.0])
        elif name == "hip_width":
            length[JOINT["pelvis"]] = 1.12
            girth[[JOINT["pelvis"]]] *= np.array([1.08, 1.0, 1.03])
        elif name == "torso_depth":
            girth[torso] *= np.array([1.0, 1.0, 1.12])
        elif name == "leg_girth":
            girth[legs] *= 1.1
        elif name == "head_size":
            length[head + [JOINT["neck"]]] *= 1.06
            girth[head] *= 1.06
        out.append((length, girth))
    return out


def _pose_correctives(v: np.ndarray, f: np.ndarray, W: np.ndarray, bulge_m: float = 0.008) -> np.ndarray:
    """posedirs (V, 3, 207): a bulge along the normal of ``bulge_m * 4 w_j w_parent * (1 - cos angle)``
    at each bent joint, linear in the diagonal of (R_j - I) as SMPL's pose features require."""
    n = vertex_normals(v, f)
    P = np.zeros((len(v), 3, 9 * (NUM_JOINTS - 1)))
    for j in range(1, NUM_JOINTS):
        m = 4.0 * W[:, j] * W[:, PARENTS[j]]
        for k in (0, 4, 8):
            P[:, :, 9 * (j - 1) + k] = -0.5 * bulge_m * m[:, None] * n
    return P


def build_model(gender: str = "neutral") -> dict:
    """Build the SMPL-layout dict of the procedural model for ``gender`` (deterministic)."""
    if gender not in GENDER_BETAS:
        raise ValueError(f"unknown gender {gender!r}; expected one of {sorted(GENDER_BETAS)}")
    J = rest_skeleton()
    v, f = _surface_mesh(J)
    v, f = _reorder_landmarks(v, f, _landmark_targets(J))
    W = _skinning_weights(v, J)
    base_v, base_J = _deformed(v, W, J, np.ones(NUM_JOINTS), np.ones((NUM_JOINTS, 3)))
    deformed = [_deformed(v, W, J, L, G) for L, G in _shape_factors()]
    shapedirs = np.stack([dv - base_v for dv, _ in deformed], axis=2)
    joint_dirs = np.stack([dj - base_J for _, dj in deformed], axis=2)
    beta = GENDER_BETAS[gender]
    v = v + shapedirs @ beta
    J = J + joint_dirs @ beta
    v, J = v - J[0], J - J[0]
    J_reg = _joint_regressor(v, J)
    kintree = np.array([[4294967295] + list(PARENTS[1:]), list(range(NUM_JOINTS))], dtype=np.int64)
    return {
        "v_template": v,
        "f": f.astype(np.uint32),
        "J_regressor": J_reg,
        "weights": W,
        "posedirs": _pose_correctives(v, f, W),
        "shapedirs": shapedirs,
        "kintree_table": kintree,
        "bs_style": "lbs",
        "bs_type": "lrotmin",
        "procedural_version": GENERATOR_VERSION,
        "gender": gender,
    }

