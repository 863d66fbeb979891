"""Stage 3 settings and the two presets: ``cpu`` (the default without a GPU: 320-pixel frames,
small networks, 14 epochs) and ``full`` (a GPU; the paper's optimiser settings)."""

from __future__ import annotations

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class Stage3Config:
    """Scale, sampling, networks and optimisation of E_S3.

    Images are shrunk to at most ``max_width`` pixels wide (0: as recorded). Each step renders
    ``rays_per_frame`` rays of ``frames_per_batch`` frames, ``person_ray_fraction`` of them on the
    person's outline and box. Each human ray takes ``coarse_samples`` stratified then
    ``fine_samples`` importance samples where it passes near the posed body; the background takes
    ``inner_samples`` inside the scene sphere and ``outer_samples`` in NeRF++'s inverted sphere;
    E_eik takes ``eikonal_points`` of the human samples per frame. An epoch visits every frame of
    the chunk once. Adam's learning rate ``lr`` (``pose_lr`` for the SMPL parameters, which stay at
    stage 2 for the first ``pose_warmup_epochs`` while the fields form) halves at each of
    ``milestones`` [epochs]. Weights: ``lambda_rgb`` (E_rgb), ``lambda_eik`` (E_eik),
    ``lambda_mask`` and ``lambda_bce`` (E_dec: the human's opacity against the person mask, and
    V2A's binary-opacity term), ``lambda_reg`` (E_reg, on θ; ``lambda_trans`` on the translation
    [per m²]). Sequences are cut into chunks of ``chunk_frames`` with ``chunk_overlap`` frames
    shared by neighbours; ``sdf_grid`` is the resolution of the canonical body's SDF prior and
    ``residual_m`` the bound of the learned correction to it [m]."""

    max_width: int = 0
    rays_per_frame: int = 1024
    frames_per_batch: int = 4
    person_ray_fraction: float = 0.5
    coarse_samples: int = 32
    fine_samples: int = 32
    inner_samples: int = 32
    outer_samples: int = 16
    eikonal_points: int = 2048
    width: int = 256
    depth: int = 4
    background_width: int = 128
    frequencies: int = 6
    sdf_grid: int = 128
    init_beta_m: float = 0.01
    residual_m: float = 0.1
    epochs: int = 600
    lr: float = 5e-4
    pose_lr: float = 5e-4
    milestones: tuple[int, ...] = (200, 500)
    pose_warmup_epochs: int = 0
    lambda_rgb: float = 1.0
    lambda_eik: float = 0.1
    lambda_mask: float = 1.0
    lambda_bce: float = 5e-4
    lambda_reg: float = 10.0
    lambda_trans: float = 10.0
    chunk_frames: int = 300
    chunk_overlap: int = 10
    eval_frames: int = 16
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.max_width < 0:
            raise ValueError(f"max_width must be 0 (as recorded) or positive, got {self.max_width}")
        if self.chunk_overlap * 2 >= self.chunk_frames:
            raise ValueError(
                f"chunk_overlap {self.chunk_overlap} must be below half of chunk_frames {self.chunk_frames}"
            )
        if min(self.rays_per_frame, self.frames_per_batch, self.coarse_samples, self.fine_samples, self.inner_samples,
               self.outer_samples, self.epochs) < 1:
            raise ValueError("rays, frames per batch, samples and epochs must be positive")

    def with_overrides(self, **kwargs: object) -> Stage3Config:
        unknown = set(kwargs) - set(self.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown stage 3 settings {sorted(unknown)}")
        return replace(self, **kwargs)


# ``full``: the paper's optimiser (Adam 5e-4, halved after 200 and 500 epochs) and weights at the
# phone's resolution. ``cpu``: at most 320 pixels wide, small networks and 14 epochs, three
# quarters of the rays on the person; to move in so few steps its learning rates are raised and
# its milestones scaled. Its chunks (160 frames) let a 300-frame sequence run as two steps side
# by side. Chosen on a demo studio sequence (60 frames) against 20 epochs, 256 or 384 rays, 4, 8
# or all frames per step, λ_reg 1, 3 or 10 and pose learning rates 5e-3 and 1e-2: none lowered
# the jitter before smoothing by more than 16 %; this one costs least for 12 %.
PRESETS = {
    "full": Stage3Config(),
    "cpu": Stage3Config(
        max_width=320,
        rays_per_frame=384,
        frames_per_batch=4,
        person_ray_fraction=0.75,
        coarse_samples=12,
        fine_samples=12,
        inner_samples=8,
        outer_samples=4,
        eikonal_points=256,
        width=64,
        depth=3,
        background_width=48,
        frequencies=4,
        sdf_grid=96,
        init_beta_m=0.01,
        residual_m=0.04,
        epochs=14,
        lr=2e-3,
        pose_lr=5e-3,
        milestones=(8, 11),
        pose_warmup_epochs=3,
        chunk_frames=160,
        chunk_overlap=10,
        eval_frames=8,
    ),
}


def preset(name: str, **overrides: object) -> Stage3Config:
    """The preset ``name`` with ``overrides`` applied."""
    if name not in PRESETS:
        raise ValueError(f"unknown stage 3 preset {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name].with_overrides(**overrides)
