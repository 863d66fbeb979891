"""The neural fields of stage 3.

Human (canonical space, metres): signed distance = the canonical body's SDF (a grid, the prior of
the shape the stage 2 betas give) + an MLP residual initialised at zero and bounded by
``residual_m`` (tanh), so optimisation starts from the fitted body and learns what the body model
lacks (clothing, hair) without carving pose errors into the shape; a feature vector feeds
the texture MLP, which maps the canonical point and the feature to RGB (the pose-dependent
shading of V2A's normal input is left to the features).
Background (world, metres): NeRF++ — an MLP inside the scene sphere (centre ``c``, radius ``R``)
and one on the inverted sphere outside it, on (unit direction from c, R/r).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage
from scipy.spatial import cKDTree
from torch import nn


def positional_encoding(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    """(…, D) → (…, D (1 + 2 F)): x, sin(2^k π x), cos(2^k π x) for k < F."""
    scales = (2.0 ** torch.arange(frequencies, device=x.device, dtype=x.dtype)) * torch.pi
    xs = x[..., None] * scales
    return torch.cat([x, torch.sin(xs).flatten(-2), torch.cos(xs).flatten(-2)], dim=-1)


def mlp(n_in: int, width: int, depth: int, n_out: int, activation: type[nn.Module] = nn.Softplus) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(depth):
        layers += [nn.Linear(n_in if k == 0 else width, width), activation()]
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers)


class SdfGrid(nn.Module):
    """Signed distance [m] of a closed triangle mesh (V, 3), (F, 3) sampled on a ``res``³ grid over
    its box plus ``margin``; queried trilinearly, plus the distance to the box outside it.

    Distances are to dense surface samples (7 per face): exact within a band of ``BAND_CELLS``
    cells of the surface, where the sign comes from the nearest sample's face normal (negative
    inside); beyond it each cell takes the nearest sample of its nearest band cell (a Euclidean
    distance transform) and the sign of the band's filled interior."""

    BAND_CELLS = 3

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, res: int, margin: float = 0.15) -> None:
        super().__init__()
        lo, hi = vertices.min(0) - margin, vertices.max(0) + margin
        tri = vertices[faces]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
        bary = np.array([[1, 1, 1], [4, 1, 1], [1, 4, 1], [1, 1, 4], [2, 2, 1], [2, 1, 2], [1, 2, 2]], float)
        bary /= bary.sum(1, keepdims=True)
        samples = np.einsum("sk,fkc->fsc", bary, tri).reshape(-1, 3)
        sample_normals = np.repeat(normals, len(bary), axis=0)
        axes = [np.linspace(lo[d], hi[d], res) for d in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(res, res, res, 3)
        spacing = (hi - lo) / (res - 1)
        band_m = self.BAND_CELLS * float(spacing.max())
        dist, idx = cKDTree(samples).query(grid.reshape(-1, 3), distance_upper_bound=band_m, workers=-1)
        band = np.isfinite(dist).reshape(res, res, res)
        nearest_band = ndimage.distance_transform_edt(~band, sampling=spacing, return_distances=False,
                                                     return_indices=True)
        idx = idx.reshape(res, res, res)[tuple(nearest_band)]
        offset = grid - samples[idx]
        dist = np.linalg.norm(offset, axis=-1)
        sign = np.sign(np.einsum("...c,...c->...", offset, sample_normals[idx]))
        inside_far = ndimage.binary_fill_holes(band) & ~band
        sign = np.where(band, np.where(sign == 0, 1.0, sign), np.where(inside_far, -1.0, 1.0))
        sdf = dist * sign
        # grid_sample's volume is (D, H, W) = (z, y, x)
        self.register_buffer("values", torch.as_tensor(sdf.transpose(2, 1, 0).copy(), dtype=torch.float32)[None, None])
        self.register_buffer("lo", torch.as_tensor(lo, dtype=torch.float32))
        self.register_buffer("hi", torch.as_tensor(hi, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """SDF (…) at points (…, 3)."""
        inside = torch.maximum(torch.minimum(x, self.hi), self.lo)
        u = (2 * (inside - self.lo) / (self.hi - self.lo) - 1).reshape(1, -1, 1, 1, 3)
        d = F.grid_sample(self.values, u, mode="bilinear", padding_mode="border", align_corners=True).reshape(
            x.shape[:-1]
        )
        return d + torch.sqrt(((x - inside) ** 2).sum(-1) + 1e-12) - 1e-6  # differentiable at 0


class HumanField(nn.Module):
    """SDF and texture of the person in canonical space."""

    def __init__(self, prior: SdfGrid, width: int, depth: int, frequencies: int, features: int = 16,
                 init_beta_m: float = 0.01, residual_m: float = 0.1) -> None:
        super().__init__()
        self.prior = prior
        self.residual_m = residual_m
        self.frequencies = frequencies
        n_pe = 3 * (1 + 2 * frequencies)
        self.geometry = mlp(n_pe, width, depth, 1 + features)
        nn.init.zeros_(self.geometry[-1].weight)
        nn.init.zeros_(self.geometry[-1].bias)
        self.texture = mlp(n_pe + features, width, max(depth - 1, 1), 3, nn.ReLU)
        self.log_beta = nn.Parameter(torch.tensor(float(np.log(init_beta_m))))

    @property
    def beta(self) -> torch.Tensor:
        """Laplace scale of the SDF-to-density conversion [m], at least 1 mm."""
        return self.log_beta.exp() + 1e-3

    def sdf(self, x_c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed distance (…) [m] and feature (…, features) at canonical points (…, 3)."""
        out = self.geometry(positional_encoding(x_c, self.frequencies))
        return self.prior(x_c) + self.residual_m * torch.tanh(out[..., 0]), out[..., 1:]

    def colour(self, x_c: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1] (…, 3) at canonical points (…, 3) with the geometry's features."""
        return torch.sigmoid(self.texture(torch.cat([positional_encoding(x_c, self.frequencies), feature], -1)))

    def density(self, sdf: torch.Tensor) -> torch.Tensor:
        """VolSDF: σ = Ψ_β(−d) / β with Ψ_β the CDF of a zero-mean Laplace of scale β [1/m]."""
        beta = self.beta
        s = -sdf
        cdf = torch.where(s <= 0, 0.5 * torch.exp(s.clamp(max=0) / beta), 1 - 0.5 * torch.exp(-s.clamp(min=0) / beta))
        return cdf / beta


class BackgroundField(nn.Module):
    """NeRF++ background around the scene sphere (``centre`` (3,), ``radius`` [m], world frame)."""

    def __init__(self, centre: np.ndarray, radius: float, width: int, frequencies: int) -> None:
        super().__init__()
        self.register_buffer("centre", torch.as_tensor(centre, dtype=torch.float32))
        self.radius = float(radius)
        self.frequencies = frequencies
        self.inner = mlp(3 * (1 + 2 * frequencies), width, 3, 4, nn.ReLU)
        self.outer = mlp(4 * (1 + 2 * frequencies), width, 3, 4, nn.ReLU)

    def inner_field(self, x_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Density [1/m] (…) and RGB (…, 3) inside the sphere."""
        out = self.inner(positional_encoding((x_world - self.centre) / self.radius, self.frequencies))
        return F.softplus(out[..., 0]), torch.sigmoid(out[..., 1:])

    def outer_field(self, direction: torch.Tensor, inverse_radius: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Density [per unit of R/r] (…) and RGB (…, 3) at unit directions (…, 3) from the centre
        and R/r in (0, 1]."""
        out = self.outer(positional_encoding(torch.cat([direction, inverse_radius[..., None]], -1), self.frequencies))
        return F.softplus(out[..., 0]), torch.sigmoid(out[..., 1:])
