"""Volume rendering of the human and the background along camera rays (world frame, metres).

A ray is ``o + t d`` with ``d`` a unit vector; the rays of several frames are rendered together,
each with the index of its frame. Human samples lie where the ray passes within ``BODY_MARGIN_M``
of the spheres around clusters of its frame's posed body vertices: ``coarse`` stratified samples,
then ``fine`` ones drawn from the coarse weights (inverse CDF); their density is VolSDF's Laplace
transform of the signed distance.
Background samples lie inside the scene sphere (stratified in t) and beyond it on NeRF++'s
inverted sphere (stratified in s = R/r). Human and inner background samples are merged in depth
order for the transmittance; the inverted sphere closes every ray.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.profiler import record_function

from emdb_core.fitting.stage3.fields import BackgroundField, HumanField
from emdb_core.fitting.stage3.skinning import PosedFrames

NEAR_M = 0.05
MIN_INVERSE_RADIUS = 1e-3  # the farthest background sample lies at most 1000 scene radii out
BODY_MARGIN_M = 0.03  # the SDF residual's bound + a few β


@dataclass
class Rendered:
    """Per ray (R,): ``rgb`` (R, 3) composite; ``opacity`` of the human alone; ``human_rgb`` (R, 3)
    the human's accumulated colour; ``background_rgb`` (R, 3) the background alone;
    ``samples`` (M, 3) the world points of the human samples and ``sample_frames`` (M,) their
    frames."""

    rgb: torch.Tensor
    opacity: torch.Tensor
    human_rgb: torch.Tensor
    background_rgb: torch.Tensor
    samples: torch.Tensor
    sample_frames: torch.Tensor


def sphere_interval(o: torch.Tensor, d: torch.Tensor, centre: torch.Tensor, radius: torch.Tensor | float
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Entry and exit t (R,) of rays (R, 3) through a sphere, and whether they hit it (R,)."""
    oc = o - centre
    b = (oc * d).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - torch.as_tensor(radius, dtype=o.dtype, device=o.device) ** 2)
    root = torch.sqrt(disc.clamp(min=0))
    return (-b - root).clamp(min=NEAR_M), -b + root, (disc > 0) & (-b + root > NEAR_M)


def body_interval(o: torch.Tensor, d: torch.Tensor, centres: torch.Tensor, radii: torch.Tensor, margin: float
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Entry and exit t (R,) of rays (R, 3) through the body, bounded by each ray's spheres
    (R, K, 3), (R, K) around clusters of posed vertices grown by ``margin`` [m], and whether the ray
    meets any (R,). A tight interval per ray keeps thin limbs between no two samples."""
    rel = centres - o[:, None]  # (R, K, 3)
    t = (rel * d[:, None]).sum(-1)
    half2 = (radii + margin) ** 2 - ((rel * rel).sum(-1) - t * t)
    near = (half2 > 0) & (t > NEAR_M)
    half = torch.sqrt(half2.clamp(min=0))
    hit = near.any(-1)
    t0 = torch.where(near, t - half, torch.inf).min(-1).values
    t1 = torch.where(near, t + half, -torch.inf).max(-1).values
    return torch.where(hit, t0.clamp(min=NEAR_M), 0.0), torch.where(hit, t1, 1.0), hit


def stratified(t0: torch.Tensor, t1: torch.Tensor, n: int, generator: torch.Generator | None) -> torch.Tensor:
    """n samples (R, n) per interval, one in each of n equal bins (jittered when ``generator``
    is given, else bin centres)."""
    u = (torch.rand(t0.shape + (n,), generator=generator, device=t0.device) if generator is not None
         else torch.full(t0.shape + (n,), 0.5, device=t0.device))
    edges = torch.arange(n, device=t0.device, dtype=t0.dtype)
    return t0[:, None] + (t1 - t0)[:, None] * (edges + u) / n


def importance(t: torch.Tensor, weights: torch.Tensor, t1: torch.Tensor, n: int,
               generator: torch.Generator | None) -> torch.Tensor:
    """n samples (R, n) by inverse transform sampling of piecewise-constant ``weights`` (R, N) on
    the bins [t_i, t_{i+1}) (the last bin ends at t1)."""
    edges = torch.cat([t, t1[:, None]], -1)
    pdf = (weights + 1e-5) / (weights + 1e-5).sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), pdf.cumsum(-1)], -1)
    u = (torch.rand(t.shape[0], n, generator=generator, device=t.device) if generator is not None
         else torch.linspace(0.5 / n, 1 - 0.5 / n, n, device=t.device).expand(t.shape[0], n)).contiguous()
    k = torch.searchsorted(cdf, u, right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = cdf.gather(-1, k - 1), cdf.gather(-1, k)
    e0, e1 = edges.gather(-1, k - 1), edges.gather(-1, k)
    return e0 + (u - c0) / (c1 - c0).clamp(min=1e-8) * (e1 - e0)


def alphas(density: torch.Tensor, t: torch.Tensor, t_end: torch.Tensor) -> torch.Tensor:
    """Opacity of each sample (R, N): 1 − exp(−σ δ), δ the distance to the next sample (to t_end
    for the last)."""
    delta = torch.diff(torch.cat([t, t_end[:, None]], -1), dim=-1).clamp(min=0)
    return 1 - torch.exp(-density * delta)


def transmittance(alpha: torch.Tensor) -> torch.Tensor:
    """Light reaching each sample (R, N) and leaving the last (R,), as (R, N + 1): the product of
    (1 − α) before it, summed in log space (a cumulative product's gradient divides by its
    factors and turns to NaN once it underflows behind an opaque sample)."""
    log_pass = torch.log(1 - alpha + 1e-10)
    return torch.exp(torch.cat([torch.zeros_like(alpha[:, :1]), log_pass.cumsum(-1)], -1))


def human_samples(human: HumanField, frames: PosedFrames, f: torch.Tensor, o: torch.Tensor, d: torch.Tensor,
                  t0: torch.Tensor, t1: torch.Tensor, n_coarse: int, n_fine: int, generator: torch.Generator | None,
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Depths (R, N), opacities (R, N), colours (R, N, 3) of the human along rays (R, 3) of
    frames ``f`` (R,)."""
    R = o.shape[0]
    with torch.no_grad():
        tc = stratified(t0, t1, n_coarse, generator)
        x_w = (o[:, None] + tc[..., None] * d[:, None]).reshape(-1, 3)
        with record_function("stage3.inverse_lbs"):
            x_c = frames.to_canonical(x_w, f.repeat_interleave(n_coarse))
        with record_function("stage3.human_coarse"):
            sdf = human.sdf(x_c)[0].reshape(R, n_coarse)
            a = alphas(human.density(sdf), tc, t1)
            w = a * transmittance(a)[:, :-1]
            t = torch.sort(torch.cat([tc, importance(tc, w, t1, n_fine, generator)], -1), -1).values
    with record_function("stage3.inverse_lbs"):
        x_c = frames.to_canonical(
            (o[:, None] + t[..., None] * d[:, None]).reshape(-1, 3), f.repeat_interleave(t.shape[1])
        )
    with record_function("stage3.human_fine"):
        sdf, feature = human.sdf(x_c)
        colour = human.colour(x_c, feature)
        alpha = alphas(human.density(sdf.reshape(R, -1)), t, t1)
    return t, alpha, colour.reshape(R, -1, 3)


def sdf_gradients(human: HumanField, frames: PosedFrames, x_world: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """World-frame gradients (N, 3) of the human SDF at world points (N, 3) of frames ``f`` (N,),
    kept in the graph (for E_eik)."""
    x_world = x_world.detach().requires_grad_(True)
    sdf = human.sdf(frames.to_canonical(x_world, f))[0]
    return torch.autograd.grad(sdf.sum(), x_world, create_graph=True)[0]


def background_samples(bg: BackgroundField, o: torch.Tensor, d: torch.Tensor, n_inner: int, n_outer: int,
                       generator: torch.Generator | None) -> tuple[torch.Tensor, ...]:
    """Inside the scene sphere: depths (R, n_inner), opacities, colours (R, n_inner, 3); on the
    inverted sphere: the composited colour (R, 3) that closes each ray."""
    _, t_exit, _ = sphere_interval(o, d, bg.centre, bg.radius)
    t = stratified(torch.full_like(t_exit, NEAR_M), t_exit, n_inner, generator)
    density, colour = bg.inner_field(o[:, None] + t[..., None] * d[:, None])
    alpha = alphas(density, t, t_exit)
    # R/r, descending; kept from 0, which float32 rounding of the last bin's jitter can reach (r = ∞)
    s = (1 - stratified(torch.zeros_like(t_exit), torch.ones_like(t_exit), n_outer, generator)).clamp(
        min=MIN_INVERSE_RADIUS
    )
    r = bg.radius / s
    oc = o[:, None] - bg.centre
    b = (oc * d[:, None]).sum(-1)
    t_out = -b + torch.sqrt((b * b - ((oc * oc).sum(-1) - r * r)).clamp(min=0))
    p = oc + t_out[..., None] * d[:, None]
    density_out, colour_out = bg.outer_field(p / r[..., None], s)
    delta = torch.cat([s[:, :-1] - s[:, 1:], torch.full_like(s[:, :1], 1e3)], -1)
    a_out = 1 - torch.exp(-density_out * delta)
    w_out = a_out * transmittance(a_out)[:, :-1]
    return t, alpha, colour, (w_out[..., None] * colour_out).sum(1)


def composite(t_h: torch.Tensor, a_h: torch.Tensor, c_h: torch.Tensor, t_b: torch.Tensor, a_b: torch.Tensor,
              c_b: torch.Tensor, far_rgb: torch.Tensor) -> torch.Tensor:
    """Colour (R, 3) of human and inner background samples merged in depth order, closed by
    ``far_rgb`` (R, 3)."""
    order = torch.argsort(torch.cat([t_h, t_b], -1), -1)
    a = torch.cat([a_h, a_b], -1).gather(-1, order)
    c = torch.cat([c_h, c_b], 1).gather(1, order[..., None].expand(-1, -1, 3))
    T = transmittance(a)
    return ((a * T[:, :-1])[..., None] * c).sum(1) + T[:, -1:] * far_rgb


def render(human: HumanField, bg: BackgroundField | None, frames: PosedFrames, f: torch.Tensor, o: torch.Tensor,
           d: torch.Tensor, n_coarse: int, n_fine: int, n_inner: int, n_outer: int,
           generator: torch.Generator | None = None) -> Rendered:
    """Render rays (R, 3) of the posed ``frames``, ray r in frame ``f[r]``; without ``bg`` only
    the human."""
    R = o.shape[0]
    with record_function("stage3.body_interval"):
        t0, t1, hit = body_interval(o, d, frames.centres[f], frames.radii[f], BODY_MARGIN_M)
    n = n_coarse + n_fine
    t_h = torch.full((R, n), 1e6, device=o.device)
    a_h = torch.zeros(R, n, device=o.device)
    c_h = torch.zeros(R, n, 3, device=o.device)
    samples = torch.zeros(0, 3, device=o.device)
    sample_frames = torch.zeros(0, dtype=torch.long, device=o.device)
    if hit.any():
        th, ah, ch = human_samples(human, frames, f[hit], o[hit], d[hit], t0[hit], t1[hit], n_coarse, n_fine, generator)
        t_h, a_h, c_h = t_h.index_put((hit,), th), a_h.index_put((hit,), ah), c_h.index_put((hit,), ch)
        samples = (o[hit][:, None] + th.detach()[..., None] * d[hit][:, None]).reshape(-1, 3)
        sample_frames = f[hit].repeat_interleave(n)
    T_h = transmittance(a_h)
    human_rgb = ((a_h * T_h[:, :-1])[..., None] * c_h).sum(1)
    opacity = 1 - T_h[:, -1]
    if bg is None:
        return Rendered(human_rgb, opacity, human_rgb, torch.zeros_like(human_rgb), samples, sample_frames)
    with record_function("stage3.background"):
        t_b, a_b, c_b, far = background_samples(bg, o, d, n_inner, n_outer, generator)
    with record_function("stage3.composite"):
        rgb = composite(t_h, a_h, c_h, t_b, a_b, c_b, far)
    T_b = transmittance(a_b)
    background_rgb = ((a_b * T_b[:, :-1])[..., None] * c_b).sum(1) + T_b[:, -1:] * far
    return Rendered(rgb, opacity, human_rgb, background_rgb, samples, sample_frames)
