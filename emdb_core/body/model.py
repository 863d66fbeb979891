"""The body model every stage uses: SMPL through ``smplx``, dense and sparse forward.

Sources, in order: a real SMPL folder (``EMDB_SMPL_DIR`` or the ``model_dir`` argument, holding
``SMPL_{NEUTRAL,MALE,FEMALE}.{pkl,npz}``, or ``smpl/`` below it) or the embedded procedural model
(:mod:`emdb_core.body.procedural`, generated once and cached under ``EMDB_CACHE_DIR``, default
``~/.cache/emdb-pipeline``). Both load through ``smplx.SMPL`` from an SMPL-layout dict.

Frames: SMPL's body frame (y up, facing +z); ``trans`` and outputs in the caller's world frame.
Shapes: B frames; vertices (B, V, 3) [m]; joints (B, 24, 3) [m] as ``smplx`` returns them
(``joints[:, :24]``: the rest joints ``J_regressor · v_shaped`` through the kinematic chain), the
joints of the public EMDB evaluation code, WHAM and TRAM, and of every metric here;
``rot_global`` (B, 24, 3, 3) global joint rotations.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import smplx
import torch
from smplx.lbs import batch_rigid_transform, batch_rodrigues

from emdb_core.body import procedural
from emdb_core.body.model_files import ModelFileError, load_model_dict, write_model_pkl
from emdb_core.body.posed_subset import PosedSubset
from emdb_core.body.skeleton import NUM_JOINTS
from emdb_core.ingest.fingerprint import file_sha256

GENDERS = ("neutral", "male", "female")
SMPL_DIR_ENV = "EMDB_SMPL_DIR"
CACHE_DIR_ENV = "EMDB_CACHE_DIR"


def cache_dir() -> Path:
    """Folder for generated artefacts such as the procedural model files."""
    return Path(os.environ.get(CACHE_DIR_ENV, Path.home() / ".cache" / "emdb-pipeline"))


def procedural_model_path(gender: str) -> Path:
    """Path of the cached procedural model for ``gender``, generated (atomically) if missing."""
    path = cache_dir() / "body" / f"PROCEDURAL_{gender.upper()}_v{procedural.GENERATOR_VERSION}.pkl"
    if not path.is_file():
        write_model_pkl(path, procedural.build_model(gender))
    return path


SMPL_HINT = ("SMPL is obtained from https://smpl.is.tue.mpg.de (register, accept the licence, download "
             "'SMPL for Python'); unset EMDB_SMPL_DIR to use the embedded procedural model")


def _smpl_names(gender: str) -> list[str]:
    short = {"neutral": "neutral", "male": "m", "female": "f"}[gender]
    return [f"SMPL_{gender.upper()}.pkl", f"SMPL_{gender.upper()}.npz",
            f"basicModel_{short}_lbs_10_207_0_v1.0.0.pkl", f"basicmodel_{short}_lbs_10_207_0_v1.1.0.pkl"]


def find_smpl_file(model_dir: str | os.PathLike, gender: str) -> Path:
    """Locate ``SMPL_{GENDER}.pkl|npz`` (also SMPL's original ``basicModel_*`` names) in a folder."""
    model_dir = Path(model_dir)
    for folder in (model_dir, model_dir / "smpl"):
        for name in _smpl_names(gender):
            if (folder / name).is_file():
                return folder / name
    raise ModelFileError(f"{model_dir}: no SMPL file for gender '{gender}' (looked for "
                         f"{', '.join(_smpl_names(gender))}, in it and in smpl/). {SMPL_HINT}")


def smpl_files(model_dir: str | os.PathLike, validate: bool = False) -> dict[str, Path]:
    """The SMPL file of each gender present in ``model_dir`` (releases may hold male and female
    only); ``validate`` also reads each one (keys, shapes). Raises :class:`ModelFileError` naming
    the folder, what was looked for and where SMPL is obtained when the folder is missing, holds
    no SMPL file, or (``validate``) holds a bad one."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ModelFileError(f"{model_dir}: SMPL folder not found ({SMPL_DIR_ENV}). {SMPL_HINT}")
    found = {}
    for gender in GENDERS:
        try:
            found[gender] = find_smpl_file(model_dir, gender)
        except ModelFileError:
            continue
    if not found:
        names = ", ".join(n for g in GENDERS for n in _smpl_names(g)[:2])
        raise ModelFileError(f"{model_dir}: no SMPL model file (looked for {names} and SMPL's basicModel_* "
                             f"names, in it and in smpl/). {SMPL_HINT}")
    if validate:
        for path in found.values():
            try:
                load_model_dict(path)
            except ModelFileError as exc:
                raise ModelFileError(f"{exc}. {SMPL_HINT}") from None
    return found


def model_version(model_dir: str | os.PathLike | None) -> str:
    """The identity of the body model that ``model_dir`` gives (None or "": the embedded procedural
    model), for data versions: ``procedural-v{generator version}``, or ``smpl-`` and the SHA-256 of
    the folder's SMPL files (each gender's content hash). Validates the files."""
    if not model_dir:
        return f"procedural-v{procedural.GENERATOR_VERSION}"
    files = smpl_files(model_dir, validate=True)
    digest = hashlib.sha256("|".join(f"{g}:{file_sha256(p)}" for g, p in sorted(files.items())).encode())
    return "smpl-" + digest.hexdigest()[:32]


@dataclass
class BodyOutput:
    """Posed body: ``vertices`` (B, V, 3), ``joints`` (B, 24, 3), ``rot_global`` (B, 24, 3, 3)."""

    vertices: torch.Tensor
    joints: torch.Tensor
    rot_global: torch.Tensor


class BodyModel(torch.nn.Module):
    """SMPL-layout body model loaded through ``smplx.SMPL``.

    ``source`` says what was loaded: ``"smpl"`` for real SMPL files, ``"procedural"`` otherwise;
    ``path`` the file and ``sha256`` its content hash."""

    def __init__(self, gender: str = "neutral", model_dir: str | os.PathLike | None = None,
                 device: str | torch.device = "cpu") -> None:
        super().__init__()
        if gender not in GENDERS:
            raise ValueError(f"unknown gender {gender!r}; expected one of {GENDERS}")
        model_dir = model_dir or os.environ.get(SMPL_DIR_ENV) or None
        self.path = find_smpl_file(model_dir, gender) if model_dir else procedural_model_path(gender)
        self.source = "smpl" if model_dir else "procedural"
        self.gender = gender
        self.sha256 = file_sha256(self.path)
        data = load_model_dict(self.path)
        with contextlib.redirect_stdout(io.StringIO()):  # smplx prints a warning about 10 betas
            self.smpl = smplx.SMPL(model_path=None, data_struct=smplx.utils.Struct(**data), num_betas=10,
                                   gender=gender, create_global_orient=False, create_body_pose=False,
                                   create_betas=False, create_transl=False)
        self.faces = np.asarray(data["f"], dtype=np.int64)
        self.register_buffer("faces_t", torch.as_tensor(self.faces))
        self.to(device)

    def identity(self) -> dict[str, str]:
        """What was loaded: source ("smpl" or "procedural"), gender, file name and the file's
        SHA-256, as recorded with fits and releases."""
        return {"source": self.source, "gender": self.gender, "file": self.path.name, "sha256": self.sha256}

    def describe(self) -> str:
        """One line for metadata: source, file and the first 12 hex digits of its SHA-256."""
        return f"{self.source} {self.path.name} (sha256 {self.sha256[:12]})"

    @property
    def device(self) -> torch.device:
        return self.smpl.v_template.device

    @property
    def num_vertices(self) -> int:
        return int(self.smpl.v_template.shape[0])

    @property
    def J_regressor(self) -> torch.Tensor:
        return self.smpl.J_regressor

    def tensor(self, x: np.ndarray | torch.Tensor) -> torch.Tensor:
        """``x`` as a tensor of the model's float type on its device (no copy where it is one)."""
        return torch.as_tensor(np.asarray(x) if not torch.is_tensor(x) else x, dtype=self.smpl.v_template.dtype,
                               device=self.device)

    def _prepare(self, poses_root, poses_body, trans, betas):
        poses_root, poses_body, trans = self.tensor(poses_root), self.tensor(poses_body), self.tensor(trans)
        B = poses_root.shape[0]
        betas = self.tensor(np.zeros(10) if betas is None else betas)
        betas = betas[None] if betas.dim() == 1 else betas  # (1, 10) when shared by all frames
        if poses_body.shape != (B, 69) or poses_root.shape != (B, 3) or trans.shape != (B, 3):
            raise ValueError(f"expected poses_root (B,3), poses_body (B,69), trans (B,3); got "
                             f"{tuple(poses_root.shape)}, {tuple(poses_body.shape)}, {tuple(trans.shape)}")
        return poses_root, poses_body, trans, betas

    def forward(self, poses_root, poses_body, trans, betas=None) -> BodyOutput:
        """Dense forward over B frames (axis-angle poses [rad], trans [m], betas (10,) or (B, 10))."""
        poses_root, poses_body, trans, betas = self._prepare(poses_root, poses_body, trans, betas)
        out = self.smpl(
            betas=betas.expand(poses_root.shape[0], -1), global_orient=poses_root, body_pose=poses_body, transl=trans
        )
        vertices = out.vertices
        joints = out.joints[:, :NUM_JOINTS]
        rot_global = self._rigid(poses_root, poses_body, betas)[1][..., :3, :3]
        return BodyOutput(vertices, joints, rot_global)

    def _rigid(self, poses_root, poses_body, betas):
        """Rotation matrices (B, 24, 3, 3), shaped rest vertices (B or 1, V, 3) and transforms A;
        betas (B or 1, 10), shaped once when shared."""
        B = poses_root.shape[0]
        rot = batch_rodrigues(torch.cat([poses_root, poses_body], dim=1).reshape(-1, 3)).view(B, NUM_JOINTS, 3, 3)
        v_shaped = self.smpl.v_template + torch.einsum("bl,vcl->bvc", betas, self.smpl.shapedirs)
        J = torch.einsum("jv,bvc->bjc", self.J_regressor, v_shaped).expand(B, -1, -1)
        _, A = batch_rigid_transform(rot, J, self.smpl.parents)
        return rot, A, v_shaped

    def forward_sparse(self, poses_root, poses_body, trans, betas, vertex_ids) -> BodyOutput:
        """Pose only ``vertex_ids`` ((K,) or per frame (B, K)): vertices (B, K, 3); joints and
        rot_global as in :meth:`forward` (see :mod:`posed_subset`)."""
        return BodyOutput(
            *self.posed_subset(betas, vertex_ids)(*self._prepare(poses_root, poses_body, trans, None)[:3])
        )

    def posed_subset(self, betas, vertex_ids) -> PosedSubset:
        """A reusable :class:`PosedSubset` of ``vertex_ids`` for fixed ``betas`` (10,)."""
        dt = self.smpl.v_template.dtype
        b = (
            torch.zeros(10, dtype=dt, device=self.device)
            if betas is None
            else torch.as_tensor(betas, dtype=dt, device=self.device)
        )
        if b.dim() != 1:
            raise ValueError(f"the sparse forward needs one betas (10,) for all frames, got {tuple(b.shape)}")
        return PosedSubset(self.smpl, b, vertex_ids)

    def rest_vertices(self, betas=None) -> np.ndarray:
        """Shaped rest-pose (T-pose) vertices (V, 3) [m] for ``betas`` (10,)."""
        b = torch.zeros(1, 10, dtype=self.smpl.v_template.dtype, device=self.device)
        if betas is not None:
            b[0] = torch.as_tensor(betas, dtype=b.dtype)
        return (
            self._rigid(torch.zeros(1, 3, device=self.device), torch.zeros(1, 69, device=self.device), b)[2][0]
            .cpu()
            .numpy()
        )


def numpy_forward(model: BodyModel, poses_root: np.ndarray, poses_body: np.ndarray, trans: np.ndarray,
                  betas: np.ndarray | None = None, batch: int = 512) -> dict[str, np.ndarray]:
    """Dense forward in batches without gradients; ``betas`` (10,) shared or (B, 10) per frame;
    returns float64 numpy arrays."""
    outs: dict[str, list[np.ndarray]] = {"vertices": [], "joints": [], "rot_global": []}
    per_frame = betas is not None and np.ndim(betas) == 2
    with torch.no_grad():
        for s in range(0, len(poses_root), batch):
            b = betas[s:s + batch] if per_frame else betas
            o = model(poses_root[s:s + batch], poses_body[s:s + batch], trans[s:s + batch], b)
            for k in outs:
                outs[k].append(getattr(o, k).double().cpu().numpy())
    return {k: np.concatenate(v) for k, v in outs.items()}

