"""Stage 3 (pixel-level refinement): the pieces against analytic answers, and the assets on a
simulated studio sequence with the cpu preset against the simulator's ground truth."""

from __future__ import annotations

import dagster as dg
import numpy as np
import pytest
import torch
import trimesh
from helpers import picture, run_sim

from emdb_assets.assets.calibration import em_source_offsets, skin_to_sensor_offsets, subject_shape
from emdb_assets.assets.evaluation import sequence_evaluation
from emdb_assets.assets.fitting.refinement import stage3_chain
from emdb_assets.assets.fitting.stages import stage1_fit, stage2_fits, stage2_smoothed
from emdb_assets.assets.sync import synced_streams
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.partitions import register
from emdb_assets.resources import BodyModelResource, CaptureRoots, Stage3Resource
from emdb_core.body.model import BodyModel
from emdb_core.body.sequence import SmplSequence
from emdb_core.evaluation.results_table import from_table
from emdb_core.fitting.stage3.chunks import chunk_ranges, merge_chunks
from emdb_core.fitting.stage3.config import preset
from emdb_core.fitting.stage3.fields import SdfGrid
from emdb_core.fitting.stage3.frames import Frames, scaled_intrinsics
from emdb_core.fitting.stage3.optimise import fit_chunk
from emdb_core.fitting.stage3.rendering import alphas, importance, sphere_interval, transmittance
from emdb_core.fitting.stage3.skinning import Skinning
from emdb_core.geometry.rotations import aa_to_matrix
from emdb_core.io.artefacts import read_table


@pytest.mark.parametrize("n, chunk, overlap", [(150, 80, 8), (60, 36, 8), (1000, 300, 10), (301, 300, 10), (40, 80, 8)])
def test_chunks_cover_the_sequence_with_overlaps(n, chunk, overlap):
    ranges = chunk_ranges(n, chunk, overlap)
    assert ranges[0][0] == 0 and ranges[-1][1] == n
    assert all(stop - start <= max(chunk, n if len(ranges) == 1 else 0) for start, stop in ranges)
    assert all(a[1] - b[0] >= overlap for a, b in zip(ranges, ranges[1:]))


def _fit(T: int, rng: np.random.Generator) -> SmplSequence:
    return SmplSequence(rng.normal(0, 0.3, (T, 3)), rng.normal(0, 0.3, (T, 69)), rng.normal(0, 1, (T, 3)), np.zeros(10),
                        frame="world", energies={"reg": rng.random(T)})


def _part(fit: SmplSequence, start: int, stop: int, dt: float = 0.0) -> tuple[int, SmplSequence]:
    part = fit.select(slice(start, stop))
    part.trans = part.trans + dt  # select slices views of fit
    return start, part


def test_merging_agreeing_chunks_gives_the_fit_back():
    fit = _fit(60, np.random.default_rng(0))
    merged = merge_chunks([_part(fit, 24, 60), _part(fit, 0, 36)], 60)
    np.testing.assert_allclose(
        aa_to_matrix(merged.poses_body.reshape(-1, 3)), aa_to_matrix(fit.poses_body.reshape(-1, 3)), atol=1e-9
    )
    np.testing.assert_allclose(merged.trans, fit.trans, atol=1e-12)
    np.testing.assert_allclose(merged.energies["reg"], fit.energies["reg"], atol=1e-12)


def test_merging_cross_fades_linearly_over_the_overlap():
    fit = _fit(60, np.random.default_rng(1))
    merged = merge_chunks([_part(fit, 0, 36), _part(fit, 24, 60, dt=1.0)], 60)
    w_second = (np.arange(12) + 1) / 13  # frames 24..35
    np.testing.assert_allclose(merged.trans[24:36] - fit.trans[24:36], np.repeat(w_second[:, None], 3, 1), atol=1e-12)
    np.testing.assert_allclose(merged.trans[:24], fit.trans[:24])
    np.testing.assert_allclose(merged.trans[36:], fit.trans[36:] + 1.0)
    with pytest.raises(ValueError, match="uncovered"):
        merge_chunks([_part(fit, 0, 20), _part(fit, 30, 60)], 60)


def test_sdf_grid_of_a_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    grid = SdfGrid(np.asarray(sphere.vertices), np.asarray(sphere.faces), res=48)
    x = torch.tensor([[0.15, 0.0, 0.0], [0.0, 0.0, -0.2], [0.0, 0.4, 0.0], [0.0, 0.0, 1.2]])
    np.testing.assert_allclose(grid(x).numpy(), [-0.15, -0.1, 0.1, 0.9], atol=0.005)  # the last lies outside the grid


def test_inverse_skinning_recovers_the_canonical_points():
    """Two frames posed at once: each frame's points go back through that frame's transforms."""
    model = BodyModel("female")
    betas = np.linspace(-1, 1, 10)
    skin = Skinning(model, betas)
    rng = np.random.default_rng(2)
    A = skin.transforms(torch.as_tensor(rng.normal(0, 0.4, (2, 3)), dtype=torch.float32),
                        torch.as_tensor(rng.normal(0, 0.3, (2, 69)), dtype=torch.float32),
                        torch.tensor([[0.3, 1.0, -2.0], [-0.5, 1.0, 1.0]]))
    frames = skin.frames(A)
    rest = skin.rest[skin.ids].repeat(2, 1)
    f = torch.arange(2).repeat_interleave(len(skin.ids))
    x_c = frames.to_canonical(frames.anchors.reshape(-1, 3), f)  # the anchors' own skinning weights
    err = (x_c - rest).norm(dim=-1).numpy()
    assert np.quantile(err, 0.99) < 1e-3 and err.max() < 0.01  # the anchor itself dominates its weights, but
    # for a few anchors, touching another body part in these random poses, a neighbour's weights mix in
    near = frames.anchors.reshape(-1, 3) + torch.as_tensor(rng.normal(0, 0.003, (len(f), 3)), dtype=torch.float32)
    assert float((frames.to_canonical(near, f) - rest).norm(dim=-1).median()) < 0.01
    assert float((frames.to_canonical(near, 1 - f) - rest).norm(dim=-1).median()) > 0.1  # the other frame's pose


def test_volume_rendering_of_a_constant_slab():
    t = torch.linspace(1.0, 2.0, 65)[:-1].expand(3, -1)
    sigma = torch.tensor([0.5, 2.0, 10.0])[:, None].expand(-1, 64)
    a = alphas(sigma, t, torch.full((3,), 2.0))
    opacity = 1 - transmittance(a)[:, -1]
    np.testing.assert_allclose(opacity.numpy(), 1 - np.exp(-np.array([0.5, 2.0, 10.0])), rtol=1e-5)


def test_sphere_interval_and_importance_sampling():
    o = torch.tensor([[0.0, 0.0, -3.0], [0.0, 2.0, -3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    t0, t1, hit = sphere_interval(o, d, torch.zeros(3), 1.0)
    np.testing.assert_allclose(t0[0].item(), 2.0, atol=1e-6)
    np.testing.assert_allclose(t1[0].item(), 4.0, atol=1e-6)
    assert hit.tolist() == [True, False]
    bins = torch.linspace(0, 1, 11)[:-1][None]
    w = torch.zeros(1, 10)
    w[0, 6] = 1.0
    samples = importance(bins, w, torch.ones(1), 200, torch.Generator().manual_seed(0))
    assert float(((samples >= 0.6) & (samples <= 0.7)).float().mean()) > 0.99


def test_rays_of_the_principal_point_follow_the_optical_axis():
    K = scaled_intrinsics(np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]]), 0.5)
    np.testing.assert_allclose(K[:2, 2], [39.5, 29.5])
    T = np.eye(4)[None].repeat(1, 0)
    T[0, :3, :3] = aa_to_matrix(np.array([0.0, np.pi / 2, 0.0]))
    T[0, :3, 3] = [1.0, 2.0, 3.0]
    frames = Frames(
        np.zeros((1, 60, 80, 3)),
        np.zeros((1, 60, 80), bool),
        np.array([[50.0, 0, 40], [0, 50.0, 30], [0, 0, 1]]),
        T,
        np.arange(1),
    )
    o, d = frames.rays(0, np.array([30 * 80 + 40]))
    np.testing.assert_allclose(o[0].numpy(), [1, 2, 3])
    np.testing.assert_allclose(d[0].numpy(), T[0, :3, 2], atol=1e-6)


def test_presets_and_bad_settings():
    assert preset("full").lr == 5e-4 and preset("full").milestones == (200, 500)
    assert (preset("full").lambda_rgb, preset("full").lambda_eik, preset("full").lambda_reg) == (1.0, 0.1, 10.0)
    assert Stage3Resource().config("cpu").max_width == preset("cpu").max_width
    assert Stage3Resource(preset="").config("cuda").epochs == preset("full").epochs  # empty: by the device
    with pytest.raises(ValueError, match="unknown stage 3 preset"):
        preset("huge")
    with pytest.raises(ValueError, match="unknown stage 3 settings"):
        preset("cpu", rays=3)
    with pytest.raises(ValueError, match="chunk_overlap"):
        preset("cpu", chunk_frames=10)


@pytest.fixture(scope="module")
def refined(tmp_path_factory):
    """A 2 s studio sequence: calibration, stages 1-2, stage 3 (cpu preset, two chunks of 36
    frames), EMP and the sequence's evaluation materialised; the output folder, the
    materialisation events and the steps."""
    root = tmp_path_factory.mktemp("stage3")
    sim = run_sim(root, sequences=1, seconds=2.0)
    instance = dg.DagsterInstance.ephemeral()
    register(instance, sim.out)
    out = root / "outputs"
    resources = pipeline_resources(CaptureRoots(raw_root=str(sim.out), output_root=str(out),
                                                ground_truth_root=str(sim.gt_out)),
                                   BodyModelResource(torch_threads=2), Stage3Resource(preset="cpu", chunk_frames=36))
    assets = [em_source_offsets, subject_shape, skin_to_sensor_offsets, synced_streams, stage1_fit, stage2_fits[0],
              stage2_smoothed, *stage3_chain(), sequence_evaluation]
    assert dg.materialize(assets, selection=[em_source_offsets], resources=resources, instance=instance).success
    result = dg.materialize(assets, selection=assets[1:], partition_key="P0_00_arm_rotations", resources=resources,
                            instance=instance)
    assert result.success
    events = {e.asset_key.to_user_string(): e.event_specific_data.materialization.metadata
              for e in result.get_asset_materialization_events()}
    steps = [e.step_key for e in result.all_events if e.event_type_value == "STEP_SUCCESS"]
    return out / "P0" / "00_arm_rotations", events, steps, sim.out / "P0" / "00_arm_rotations"


@pytest.mark.slow
def test_stage3_runs_one_step_per_chunk(refined):
    folder, events, steps, _ = refined
    chunk_steps = sorted(s for s in steps if "stage3_chunk" in s)
    assert chunk_steps == ["stage3_fit.stage3_chunk[frames_00000_00036]", "stage3_fit.stage3_chunk[frames_00024_00060]"]
    assert sorted(p.name for p in (folder / "stage3_fit_steps").iterdir()) == [
        "stage3_chunk_frames_00000_00036_result.npz", "stage3_chunk_frames_00024_00060_result.npz",
        "stage3_plan_result_frames_00000_00036.npz", "stage3_plan_result_frames_00024_00060.npz"]
    meta = events["stage3_fit"]
    assert meta["chunks"].value == 2 and meta["frames"].value == 60
    assert picture(meta, "rendered_frame").std() > 0 and picture(meta, "loss_curves").std() > 0
    fit = SmplSequence.load(folder / "stage3_fit.npz")
    assert fit.n_frames == 60 and fit.frame == "world" and np.isfinite(fit.poses_body).all()


@pytest.mark.slow
def test_stage3_explains_the_silhouette_without_losing_accuracy(refined):
    """On the capture bench (a clothed person, not an SMPL body), scored by ``sequence_evaluation``
    like every fit: stage 3's rendered human explains the person mask better than stage 2's mesh
    and its own mesh does too, and MPJPE-PA and MPJAE-PA are no worse than stage 2's. Its jitter is
    printed, not asserted: on the bench whose phone errs slowly, the `cpu` preset raises the jitter
    before smoothing instead of lowering it (docs/experiments.md, stage 3)."""
    folder, events, _, _ = refined
    s3 = np.load(folder / "stage3_fit.npz")
    iou2, iou3, iou_r = s3["iou_stage2"].mean(), s3["iou_mesh"].mean(), s3["iou_render"].mean()
    results = from_table(read_table(folder / "sequence_evaluation.parquet"))
    acc = {m: r[0] for (p, m), r in results.items() if p == "accuracy"}
    assert sorted(acc) == ["emp_fit", "stage1_fit", "stage2_fit", "stage2_smoothed", "stage3_fit"]
    mpjpe = {m: float(r.per_frame["mpjpe_pa_mm"].mean()) for m, r in acc.items()}
    mpjae = {m: float(r.per_frame["mpjae_pa_deg"].mean()) for m, r in acc.items()}
    jitter = {m: r.per_sequence["jitter_no_trans"] for m, r in acc.items()}
    measured = {"iou": (iou2, iou3, iou_r), "mpjpe": mpjpe, "mpjae": mpjae, "jitter": jitter}
    print(measured)  # shown with pytest -rP
    assert iou_r > iou2 + 0.05 and iou3 > iou2, measured
    assert mpjpe["stage3_fit"] <= mpjpe["stage2_fit"] and mpjae["stage3_fit"] <= mpjae["stage2_fit"], measured
    assert mpjpe["emp_fit"] <= mpjpe["stage2_fit"], measured
    chunk = np.load(folder / "stage3_fit_steps" / "stage3_chunk_frames_00000_00036_result.npz")
    assert chunk["curve_total"][-1] < chunk["curve_total"][0]
    assert events["stage3_fit"]["preset"].value == "cpu (chunk_frames 36)"


@pytest.mark.slow
@pytest.mark.skipif(not torch.cuda.is_available(), reason="the CUDA path needs a GPU (run on the device machine)")
def test_stage3_cuda_path_matches_the_cpu_fit(refined):
    """The first chunk again on CUDA (the nearest-anchor search by cdist instead of the k-d tree):
    a finite fit whose rendered human explains the mask as well as the CPU's, within 0.05 IoU."""
    folder, _, _, raw = refined
    cpu = np.load(folder / "stage3_fit_steps" / "stage3_chunk_frames_00000_00036_result.npz")
    stage2 = SmplSequence.load(folder / "stage2_fit.npz")
    model = BodyModel(str(np.load(folder / "subject_shape.npz")["gender"]), device="cuda")
    result = fit_chunk(model, stage2, raw, 0, 36, preset("cpu", chunk_frames=36, device="cuda"))
    assert np.isfinite(result.fit.poses_body).all() and np.isfinite(result.fit.trans).all()
    assert abs(result.iou_render.mean() - cpu["iou_render"].mean()) < 0.05, (result.iou_render, cpu["iou_render"])
