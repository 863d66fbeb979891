"""E_S3 over one chunk of frames: the human and background fields and the SMPL parameters Ω of
every frame optimised jointly with Adam (paper eq. E_S3; the terms in
:mod:`emdb_core.fitting.stage3.terms`):

    E_S3 = λ_rgb E_rgb + λ_eik E_eik + E_dec + E_reg

E_reg is per frame, averaged over the frames of a step.

The output is Ω^S3 of the chunk, the loss curves per epoch, the silhouette IoU of stage 2's mesh,
stage 3's mesh and stage 3's rendered human against the mask on evenly spaced frames, and a
rendered preview frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.profiler import record_function

from emdb_core.body.model import BodyModel
from emdb_core.body.sequence import SmplSequence
from emdb_core.fitting.stage3.config import Stage3Config
from emdb_core.fitting.stage3.fields import BackgroundField, HumanField, SdfGrid
from emdb_core.fitting.stage3.frames import Frames, load_frames
from emdb_core.fitting.stage3.rendering import Rendered, render, sdf_gradients
from emdb_core.fitting.stage3.silhouettes import iou, mesh_masks
from emdb_core.fitting.stage3.skinning import PosedFrames, Skinning
from emdb_core.fitting.stage3.terms import e_dec, e_eik, e_reg, e_rgb

TERMS = ("rgb", "eik", "dec", "reg", "total")  # the weighted terms of E_S3 (paper names), and their sum
MAX_SKIPPED = 3  # steps with a non-finite loss or gradient a chunk may skip (or 1 %) before it fails
STEP_LABEL = "stage3.step"  # profiler label of one Adam step; its parts are labelled "stage3.<part>"
SCENE_MARGIN_M = 2.5


@dataclass
class ChunkResult:
    """Stage 3 on frames [start, stop): ``fit`` (stop − start frames, world), ``curves`` term →
    per-epoch mean (epochs,), ``eval_frames`` (E,) sequence indices with the IoU of stage 2's mesh,
    stage 3's mesh and stage 3's rendered human there, and ``preview`` (H, 4 W, 3) uint8 of frame
    ``preview_frame``: the input, the human, the background, the composite."""

    start: int
    stop: int
    fit: SmplSequence
    curves: dict[str, np.ndarray]
    eval_frames: np.ndarray
    iou_stage2: np.ndarray
    iou_mesh: np.ndarray
    iou_render: np.ndarray
    preview: np.ndarray
    preview_frame: int

    def arrays(self) -> dict[str, np.ndarray]:
        out = self.fit.arrays()
        out.update({f"curve_{k}": v for k, v in self.curves.items()})
        out.update(range=np.array([self.start, self.stop]), eval_frames=self.eval_frames, iou_stage2=self.iou_stage2,
                   iou_mesh=self.iou_mesh, iou_render=self.iou_render, preview=self.preview,
                   preview_frame=np.int64(self.preview_frame))
        return out

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> ChunkResult:
        start, stop = (int(x) for x in a["range"])
        return cls(
            start,
            stop,
            SmplSequence.from_arrays(a),
            {k[6:]: a[k] for k in a if k.startswith("curve_")},
            a["eval_frames"],
            a["iou_stage2"],
            a["iou_mesh"],
            a["iou_render"],
            a["preview"],
            int(a["preview_frame"]),
        )


class _Scene(torch.nn.Module):
    """Everything E_S3 optimises for one chunk."""

    def __init__(self, model: BodyModel, stage2: SmplSequence, frames: Frames, cfg: Stage3Config) -> None:
        super().__init__()
        self.skin = Skinning(model, stage2.betas)
        self.human = HumanField(SdfGrid(self.skin.rest.cpu().numpy(), model.faces, cfg.sdf_grid), cfg.width, cfg.depth,
                                cfg.frequencies, init_beta_m=cfg.init_beta_m, residual_m=cfg.residual_m)
        ids = frames.frame_ids
        anchors = np.concatenate([frames.T_world_cam[:, :3, 3], stage2.trans[ids]])
        centre = anchors.mean(0)
        radius = np.linalg.norm(anchors - centre, axis=1).max() + SCENE_MARGIN_M
        self.background = BackgroundField(centre, radius, cfg.background_width, cfg.frequencies)
        omega_s2 = np.concatenate([stage2.poses_root, stage2.poses_body, stage2.trans], 1)[ids]
        # Ω of every frame as rows of a sparse embedding: SparseAdam keeps each frame's moments and
        # moves a frame only when a step renders it, whatever the chunk's length
        self.omega = torch.nn.Embedding(len(ids), 75, sparse=True)
        self.omega.weight.data = torch.as_tensor(omega_s2, dtype=torch.float32)
        self.register_buffer("omega_s2", torch.as_tensor(omega_s2, dtype=torch.float32))

    def transforms(self, idx: torch.Tensor) -> torch.Tensor:
        omega = self.omega(idx)
        return self.skin.transforms(omega[:, :3], omega[:, 3:72], omega[:, 72:])

    def e_reg(self, idx: torch.Tensor, cfg: Stage3Config) -> torch.Tensor:
        """E_reg per frame (len(idx),) of chunk frames ``idx``."""
        return e_reg(self.omega(idx), self.omega_s2[idx], cfg.lambda_reg, cfg.lambda_trans)


def _render(scene: _Scene, frames: PosedFrames, f: torch.Tensor, o: torch.Tensor, d: torch.Tensor, cfg: Stage3Config,
            generator: torch.Generator | None, background: bool = True) -> Rendered:
    return render(scene.human, scene.background if background else None, frames, f, o, d, cfg.coarse_samples,
                  cfg.fine_samples, cfg.inner_samples, cfg.outer_samples, generator)


def render_frame(scene: _Scene, frames: Frames, i: int, cfg: Stage3Config, background: bool = True,
                 block: int = 4096) -> Rendered:
    """Every pixel of chunk frame ``i`` without gradients (deterministic samples), in blocks."""
    device = scene.omega_s2.device
    with torch.no_grad():
        posed = scene.skin.frames(scene.transforms(torch.tensor([i], device=device)))
        o, d = frames.rays(i, device=device)
        f = torch.zeros(len(o), dtype=torch.long, device=device)
        parts = [_render(scene, posed, f[s:s + block], o[s:s + block], d[s:s + block], cfg, None, background)
                 for s in range(0, len(o), block)]
    return Rendered(*(torch.cat([getattr(p, name) for p in parts]) for name in Rendered.__dataclass_fields__))


def _step_losses(scene: _Scene, frames: Frames, idx: np.ndarray, cfg: Stage3Config, rng: np.random.Generator,
                 generator: torch.Generator, rgb_t: torch.Tensor, mask_t: torch.Tensor) -> dict[str, torch.Tensor]:
    """The terms of E_S3 on ``cfg.rays_per_frame`` rays of each chunk frame in ``idx``, rendered
    together."""
    device = scene.omega_s2.device
    with record_function("stage3.pose_frames"):
        posed = scene.skin.frames(scene.transforms(torch.as_tensor(idx, device=device)))
    with record_function("stage3.rays"):
        o, d, f, target, mask = [], [], [], [], []
        for j, i in enumerate(idx):
            pixels = frames.sample_pixels(i, cfg.rays_per_frame, cfg.person_ray_fraction, rng)
            o_i, d_i = frames.rays(i, pixels, device)
            px = torch.as_tensor(pixels, device=device)
            o.append(o_i)
            d.append(d_i)
            f.append(torch.full((len(pixels),), j, dtype=torch.long, device=device))
            target.append(rgb_t[i][px])
            mask.append(mask_t[i][px])
    out = _render(scene, posed, torch.cat(f), torch.cat(o), torch.cat(d), cfg, generator)
    opacity = out.opacity.clamp(1e-4, 1 - 1e-4)
    if len(out.samples):
        with record_function("stage3.eikonal"):
            pick = torch.randperm(len(out.samples), generator=generator, device=device)[:cfg.eikonal_points * len(idx)]
            eik = cfg.lambda_eik * e_eik(sdf_gradients(scene.human, posed, out.samples[pick], out.sample_frames[pick]))
    else:
        eik = torch.zeros((), device=device)
    terms = {"rgb": cfg.lambda_rgb * e_rgb(out.rgb, torch.cat(target)), "eik": eik,
             "dec": e_dec(opacity, torch.cat(mask), cfg.lambda_mask, cfg.lambda_bce),
             "reg": scene.e_reg(torch.as_tensor(idx, device=device), cfg).mean()}
    terms["total"] = sum(terms.values())
    return terms


def _finite(loss: torch.Tensor, optimisers: list[torch.optim.Optimizer]) -> bool:
    """Whether a step's loss and every gradient are finite."""
    grads = [p.grad for o in optimisers for g in o.param_groups for p in g["params"] if p.grad is not None]
    return bool(torch.isfinite(loss)) and all(bool(torch.isfinite(g.coalesce().values() if g.is_sparse else g).all())
                                              for g in grads)


def _preview(frames: Frames, i: int, out: Rendered) -> np.ndarray:
    W, H = frames.size
    human = out.human_rgb + (1 - out.opacity[:, None])  # over white
    panels = [torch.as_tensor(frames.rgb[i]).reshape(-1, 3), human, out.background_rgb, out.rgb]
    img = torch.cat([p.detach().cpu().reshape(H, W, 3).clamp(0, 1) for p in panels], 1)
    return (img.numpy() * 255).round().astype(np.uint8)


def _optimisers(scene: _Scene, cfg: Stage3Config) -> tuple[list[torch.optim.Optimizer], list]:
    """Adam on the fields' networks (``lr``) and SparseAdam on Ω (``pose_lr``, held at zero for the
    first ``pose_warmup_epochs`` while the fields learn the stage 2 body), both halved at every
    milestone epoch; and their schedules, stepped once per epoch."""
    networks = [*scene.human.parameters(), *scene.background.parameters()]
    optimisers = [torch.optim.Adam(networks, lr=cfg.lr), torch.optim.SparseAdam([scene.omega.weight], lr=cfg.pose_lr)]

    def halvings(epoch: int) -> float:
        return 0.5 ** sum(epoch >= m for m in cfg.milestones)

    schedules = [
        torch.optim.lr_scheduler.LambdaLR(optimisers[0], halvings),
        torch.optim.lr_scheduler.LambdaLR(optimisers[1], lambda e: halvings(e) * (e >= cfg.pose_warmup_epochs)),
    ]
    return optimisers, schedules


class _ChunkOptimisation:
    """The Adam loop of one chunk: its steps, the steps it skipped and their limit."""

    def __init__(self, scene: _Scene, frames: Frames, cfg: Stage3Config, seed: int, where: str,
                 log: Callable[[str], None]) -> None:
        self.scene, self.frames, self.cfg, self.where, self.log = scene, frames, cfg, where, log
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator(device=cfg.device).manual_seed(seed)
        device, n = scene.omega_s2.device, len(frames.frame_ids)
        self.rgb = torch.as_tensor(frames.rgb, device=device).reshape(n, -1, 3)
        self.mask = torch.as_tensor(frames.mask, dtype=torch.float32, device=device).reshape(n, -1)
        self.optimisers, self.schedules = _optimisers(scene, cfg)
        self.steps = self.skipped = 0

    def step(self, idx: np.ndarray, epoch: int) -> dict[str, torch.Tensor]:
        """One Adam step on the frames ``idx``, skipped where the loss or a gradient is not finite
        (FloatingPointError past :data:`MAX_SKIPPED` or 1 % of the steps); returns the terms."""
        with record_function(STEP_LABEL):
            for optimiser in self.optimisers:
                optimiser.zero_grad(set_to_none=True)
            terms = _step_losses(self.scene, self.frames, idx, self.cfg, self.rng, self.generator, self.rgb, self.mask)
            with record_function("stage3.backward"):
                terms["total"].backward()
            if _finite(terms["total"], self.optimisers):
                with record_function("stage3.adam"):
                    for optimiser in self.optimisers:
                        optimiser.step()
            else:
                self.skipped += 1
                self.log(f"stage 3 {self.where} epoch {epoch + 1}: step {self.steps + 1} has a non-finite loss or "
                         f"gradient; skipped ({self.skipped} so far)")
                if self.skipped > max(MAX_SKIPPED, self.steps // 100):
                    raise FloatingPointError(f"stage 3 on {self.where} diverged: {self.skipped} of {self.steps + 1} "
                                             "steps had non-finite losses or gradients")
        self.steps += 1
        return terms

    def epoch(self, epoch: int) -> dict[str, float]:
        """One pass over the chunk's frames in a random order, ``frames_per_batch`` a step; the
        terms' means over its steps (a skipped step's non-finite terms count as 0)."""
        n, per = len(self.frames.frame_ids), self.cfg.frames_per_batch
        order = self.rng.permutation(n)
        batches = [order[s:s + per] for s in range(0, n, per)]
        sums = dict.fromkeys(TERMS, 0.0)
        for idx in batches:
            terms = self.step(idx, epoch)
            for k in TERMS:
                sums[k] += float(terms[k].detach()) / len(batches) if torch.isfinite(terms[k]) else 0.0
        for schedule in self.schedules:
            schedule.step()
        return sums


def fit_chunk(model: BodyModel, stage2: SmplSequence, seq_dir: Path, start: int, stop: int, cfg: Stage3Config,
              log: Callable[[str], None] = lambda _: None) -> ChunkResult:
    """Minimise E_S3 on frames [start, stop) of the raw sequence ``seq_dir``, initialised with the
    world-frame ``stage2`` fit of the whole sequence; ``log`` gets the terms ten times."""
    if stage2.frame != "world":
        raise ValueError(f"stage 3 refines a world-frame fit, got frame {stage2.frame!r}")
    began = time.perf_counter()
    torch.manual_seed(cfg.seed + start)
    frames = load_frames(seq_dir, start, stop, cfg.max_width)
    scene = _Scene(model, stage2, frames, cfg).to(cfg.device)
    where = f"frames [{start}, {stop})"
    run = _ChunkOptimisation(scene, frames, cfg, cfg.seed + start, f"{seq_dir}: {where}", log)
    curves = {k: np.zeros(cfg.epochs) for k in TERMS}
    for epoch in range(cfg.epochs):
        sums = run.epoch(epoch)
        for k in TERMS:
            curves[k][epoch] = sums[k]
        if epoch % max(cfg.epochs // 10, 1) == 0 or epoch == cfg.epochs - 1:
            log(f"stage 3 {where} epoch {epoch + 1}/{cfg.epochs}: " + ", ".join(f"{k} {sums[k]:.4f}" for k in TERMS))
    scene.eval()
    result = _evaluate(model, stage2, scene, frames, cfg, start, stop, curves)
    seconds = time.perf_counter() - began
    result.fit.stats.update(epochs=cfg.epochs, steps=run.steps, skipped_steps=run.skipped,
                            beta_m=float(scene.human.beta.detach()), seconds=seconds,
                            seconds_per_frame=seconds / len(frames.frame_ids))
    return result


def _evaluate(
    model: BodyModel,
    stage2: SmplSequence,
    scene: _Scene,
    frames: Frames,
    cfg: Stage3Config,
    start: int,
    stop: int,
    curves: dict[str, np.ndarray],
) -> ChunkResult:
    n = stop - start
    idx = torch.arange(n, device=scene.omega_s2.device)
    with torch.no_grad():
        reg = scene.e_reg(idx, cfg).cpu().numpy().astype(np.float64)
    omega = scene.omega.weight.detach().cpu().numpy().astype(np.float64)
    fit = SmplSequence(omega[:, :3], omega[:, 3:72], omega[:, 72:], stage2.betas, stage2.gender, "world",
                       {"reg": reg}, {f"final_{k}": float(v[-1]) for k, v in curves.items()})
    local = np.unique(np.linspace(0, n - 1, min(cfg.eval_frames, n)).round().astype(int))
    size = frames.size
    m2 = mesh_masks(model, stage2, local + start, frames.K, frames.T_world_cam[local], size)
    m3 = mesh_masks(model, fit, local, frames.K, frames.T_world_cam[local], size)
    iou2, iou3, iou_r = [], [], []
    for k, i in enumerate(local):
        opacity = render_frame(scene, frames, int(i), cfg, background=False).opacity.cpu().numpy()
        iou2.append(iou(m2[k], frames.mask[i]))
        iou3.append(iou(m3[k], frames.mask[i]))
        iou_r.append(iou(opacity.reshape(size[1], size[0]) > 0.5, frames.mask[i]))
    mid = n // 2
    preview = _preview(frames, mid, render_frame(scene, frames, mid, cfg))
    return ChunkResult(
        start, stop, fit, curves, local + start, np.array(iou2), np.array(iou3), np.array(iou_r), preview, start + mid
    )
