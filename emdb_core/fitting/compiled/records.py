"""The typed records the kernels take: named tuples of contiguous arrays, each field's dtype and
dimensions in its annotation, so a kernel reads ``chain.J_rest`` instead of its 3rd positional
argument and its numba signature is written from the records (:func:`numba_type`).

Build records with :func:`build` only: it converts every field to the dtype and C layout of its
annotation and checks its number of dimensions, so a record always has the type the kernels
were compiled for (numba refuses any other: the signatures are explicit).

Shapes: J joints, K posed vertices of a body, V vertices the blend data hold, F pose-blend
features, W skinning weights per vertex, S sensors, T frames of a sequence, B frames of a batch,
P depth points per frame, N triangles per frame.
"""

from __future__ import annotations

from typing import Annotated, Any, NamedTuple, get_type_hints

import numpy as np
import torch
from numba import types

I8_1 = Annotated[np.ndarray, types.int64[::1]]
I8_2 = Annotated[np.ndarray, types.int64[:, ::1]]
I8_3 = Annotated[np.ndarray, types.int64[:, :, ::1]]
F8_1 = Annotated[np.ndarray, types.float64[::1]]
F8_2 = Annotated[np.ndarray, types.float64[:, ::1]]
F8_3 = Annotated[np.ndarray, types.float64[:, :, ::1]]
F8_4 = Annotated[np.ndarray, types.float64[:, :, :, ::1]]
B1_2 = Annotated[np.ndarray, types.boolean[:, ::1]]
F8 = Annotated[float, types.float64]


class Chain(NamedTuple):
    """The kinematic tree: ``parents`` (J,) (every joint after its parent), rest joints ``J_rest``
    (J, 3) [m] of the subject's β."""

    parents: I8_1
    J_rest: F8_2


class Blend(NamedTuple):
    """Shape-blended rest vertices ``v_shaped`` (V, 3) [m]; the pose-blend features that move one of
    them, ``feat`` (F,) (indices into SMPL's 9 (J - 1) features) and their blend shapes ``posedirs``
    (V, 3, F), vertex-major; each vertex's nonzero skinning weights ``w_val`` (V, W) on the joints
    ``w_joint`` (V, W), largest first (zero-padded)."""

    v_shaped: F8_2
    feat: I8_1
    posedirs: F8_3
    w_joint: I8_2
    w_val: F8_2


class SensorModel(NamedTuple):
    """The S sensors on a body posed as a :class:`Blend` of vertices: their vertices ``ids`` (K,)
    into it; per sensor, its anchor and tangent helper vertex ``anchor``, ``helper`` (S,), the
    ``n_faces`` (S,) first of its incident triangles ``faces`` (S, F_max, 3) (all in ``ids``' order),
    and the calibrated skin-to-sensor offsets ``v_off`` (S, 3) [m], ``Q_off`` (S, 3, 3)."""

    ids: I8_1
    anchor: I8_1
    helper: I8_1
    faces: I8_3
    n_faces: I8_1
    v_off: F8_2
    Q_off: F8_3


class Measurements(NamedTuple):
    """EM measurements of T frames: positions ``p_em`` (T, S, 3) [m], orientations ``R_em``
    (T, S, 3, 3), EM-local frame, and ``valid`` (T, S)."""

    p_em: F8_3
    R_em: F8_4
    valid: B1_2


class RecWeights(NamedTuple):
    """E_rec's weights of the squared position [1/m²] and rotation residuals, λ_rec included."""

    w_p: F8
    w_r: F8


class PoseBounds(NamedTuple):
    """E_bp: per bounded joint, its first pose column ``index`` (J_b,), anatomical basis ``axes``
    (J_b, 3, 3) and angle ranges ``lo``, ``hi`` (J_b, 3) [rad]; its weight ``w_bp``."""

    index: I8_1
    axes: F8_3
    lo: F8_2
    hi: F8_2
    w_bp: F8


class Stage1Out(NamedTuple):
    """What the E_S1 kernel writes: ``rec`` and ``bp`` (B,), the gradient of their sum ``grad`` (B, 75)."""

    rec: F8_1
    bp: F8_1
    grad: F8_2


class Keypoints(NamedTuple):
    """Where each of the 25 BODY_25 keypoints comes from: ``kind`` (25,) 0 a joint, 1 a landmark
    vertex, 2 the mid-hip; ``index`` (25,) the joint, or the landmark's place in the layout."""

    kind: I8_1
    index: I8_1


class WorldData(NamedTuple):
    """Stage 2's data of T frames, world frame: masked depth points ``points`` (T, P, 3) [m] (the
    first ``n_points`` (T,) of each frame), detected keypoints ``keypoints`` (T, 25, 3) [px, px,
    confidence], camera poses ``T_cw`` (T, 4, 4) and intrinsics ``K`` (3, 3), stage 1's parameters
    ``x_s1`` (T, 75) (EM-local)."""

    points: F8_3
    n_points: I8_1
    keypoints: F8_3
    T_cw: F8_3
    K: F8_2
    x_s1: F8_2


class WorldWeights(NamedTuple):
    """E_S2's weights: λ_2D, the confidence threshold τ, Geman-McClure's σ and the factor from
    pixels to its unit, λ_pcl, λ_prior (0: no E_prior) and E*_rec's position and rotation weights
    (λ_rec included; both 0: no E*_rec)."""

    lam_2d: F8
    tau: F8
    sigma: F8
    pixel_scale: F8
    lam_pcl: F8
    lam_prior: F8
    w_p: F8
    w_r: F8


class Layout(NamedTuple):
    """One batch's sparse bodies: its frames ``frames`` (B,) of the sequence, each posing the
    vertices ``ids`` (B, K) (the BODY_25 landmarks first) whose local triangles ``tri`` (B, N, 3)
    are its depth points' closest."""

    frames: I8_1
    ids: I8_2
    tri: I8_3


class Stage2Out(NamedTuple):
    """What the E_S2 kernel writes: the weighted terms (B,) and the gradient of their sum (B, 75)."""

    e2d: F8_1
    pcl: F8_1
    rec_star: F8_1
    prior: F8_1
    grad: F8_2


def _field_types(cls: type) -> list[Any]:
    hints = get_type_hints(cls, include_extras=True)
    return [hints[name].__metadata__[0] for name in cls._fields]


def numba_type(cls: type) -> types.Type:
    """The numba type of every record of ``cls``, as :func:`build` makes them."""
    return types.BaseTuple.from_types(_field_types(cls), cls)


def build(cls: type, **fields: Any) -> Any:
    """A record of ``cls`` from arrays, tensors or numbers, each converted to its field's type;
    raises ValueError naming the field whose number of dimensions is wrong."""
    values = []
    for name, nb in zip(cls._fields, _field_types(cls)):
        value = fields[name]
        if isinstance(nb, types.Array):
            if torch.is_tensor(value):
                value = value.detach().cpu().numpy()
            value = np.ascontiguousarray(value, dtype=np.dtype(str(nb.dtype)))
            if value.ndim != nb.ndim:
                raise ValueError(f"{cls.__name__}.{name} must have {nb.ndim} dimensions, got shape {value.shape}")
        else:
            value = float(value)
        values.append(value)
    return cls(*values)
