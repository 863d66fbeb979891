"""The temporal refinement of stage 2 (``emdb_core.fitting.temporal``): the window solve on an
analytic case, the prior's weight against its error model, the Hessians against the energy, and
on the bench (paper noise, through the Dagster assets) the refined fit and EMP against stage 2."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import KEYS, MOVING, STUDIO

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import SmplSequence
from emdb_core.evaluation import metrics as M
from emdb_core.evaluation.against_reference import evaluate_fits
from emdb_core.evaluation.image_alignment import image_evidence
from emdb_core.evaluation.protocols import pooled
from emdb_core.fitting.evaluator import N_PARAMS
from emdb_core.fitting.inputs import load_sequence_inputs
from emdb_core.fitting.smoothing import smooth_fit
from emdb_core.fitting.stage2 import Stage2Config, Stage2Problem
from emdb_core.fitting.temporal import TemporalConfig, frame_hessians, jerk_weight, solve_window
from emdb_core.io.artefacts import read_arrays
from emdb_core.io.release_reader import load_sequence
from emdb_core.sensors.body_sensors import BodySensors

HARDER = (15, 31, 61, 121)  # Savitzky-Golay windows [frames] of ever harder smoothing of stage 2


def test_a_frame_without_data_is_put_back_on_the_motion():
    """Points = parameters (G = I), a quadratic path (no jerk), every frame held stiffly by its data
    but one whose data say nothing and whose estimate is 10 cm off: the solve puts that frame on
    the path and leaves the others where their data hold them."""
    W, k = 24, 11
    t = np.arange(W)[:, None]
    rng = np.random.default_rng(0)
    a, b, c = (rng.normal(0, s, N_PARAMS) for s in (1.0, 0.05, 0.002))
    path = a + b * t + c * t ** 2  # (W, 75)
    estimate = path.copy()
    estimate[k] += 0.1
    H = np.repeat(1e6 * np.eye(N_PARAMS)[None], W, axis=0)
    H[k] = 0.0
    G = np.repeat(np.eye(N_PARAMS)[None], W, axis=0)
    delta = solve_window(H, estimate.reshape(W, 25, 3), G, lam=50.0)
    np.testing.assert_allclose(estimate[k] + delta[k], path[k], atol=1e-6)
    assert np.abs(np.delete(delta, k, axis=0)).max() < 1e-6


def test_the_jerk_weight_is_its_error_model():
    """λ = 2σ_p² / σ_j² in E_S2's unit: Gaussian third differences of per-axis SD σ_j drawn from it,
    on the joints the jitter counts (its other joints zeroed, kept in the mean), have the jitter
    the configuration names; a slower motion prior weighs the jerk more, and E*_rec weighed twice
    halves λ."""
    cfg = TemporalConfig()
    lam = jerk_weight(cfg, Stage2Config())
    var_p = (0.01 ** 2 + 0.005 ** 2) / 3  # the EM hardware's and the skin's position errors per axis
    sigma_j = np.sqrt(2 * var_p / lam)
    jerk = np.random.default_rng(0).normal(0, sigma_j, (10_000, 24, 3))
    jerk[:, list(M.JITTER_ZEROED_JOINTS)] = 0.0
    jitter = np.linalg.norm(jerk, axis=-1).mean() * cfg.fps ** 3 / 10
    assert jitter == pytest.approx(cfg.motion_jitter, rel=0.01)
    assert cfg.motion_jitter == pytest.approx(3.5 + 2 * 1.0)  # the paper's EMP jitter, mean + 2 SD
    assert jerk_weight(TemporalConfig(motion_jitter=2.0), Stage2Config()) > lam
    assert jerk_weight(cfg, Stage2Config(lambda_rec=2.0)) == pytest.approx(lam / 2)


def test_hessians_are_the_energys_curvature(sim, fitted):
    """On stage 2's fit of the studio sequence: every Hessian positive semi-definite, and along its
    stiffest direction the energy's own second difference equals the predicted curvature."""
    out, _ = fitted
    art = out / "P0" / STUDIO
    inputs = load_sequence_inputs(sim.out / "P0" / STUDIO, art / "synced_streams.npz", art / "subject_shape.npz",
                                  art / "skin_to_sensor_offsets.npz")
    s1, s2 = (SmplSequence.from_arrays(read_arrays(art / f"{n}.npz")) for n in ("stage1_fit", "stage2_fit"))
    problem = Stage2Problem(BodySensors(BodyModel(inputs.gender)), inputs, s1, Stage2Config())
    x = np.concatenate([s2.poses_root, s2.poses_body, s2.trans], axis=1)
    H_all = frame_hessians(problem, x, 1e-3, 128)
    assert np.linalg.eigvalsh(H_all).min() > -1e-9 * np.abs(H_all).max()
    frames = slice(40, 48)
    H = H_all[frames]
    energy = problem.energy.on_layout(frames, problem.select_faces(frames, problem.dense_vertices(x[frames])))
    w, V = np.linalg.eigh(H)
    h = 1e-3
    v = V[:, :, -1]
    second = (energy.value_and_grad(x[frames] + h * v)[0] + energy.value_and_grad(x[frames] - h * v)[0]
              - 2 * energy.value_and_grad(x[frames])[0]) / h ** 2
    np.testing.assert_allclose(second, w[:, -1], rtol=0.1)


@pytest.fixture(scope="module")
def refined(sim, pipeline):
    """Pooled Table 1 and image figures of stage 2, the temporal refinement and EMP per sequence."""
    roots, _, _ = pipeline
    out = {}
    for seq in (STUDIO, MOVING):
        ref = load_sequence(sim.gt_out / "P0" / seq)
        fits = {name: SmplSequence.from_arrays(read_arrays(roots.outputs / "P0" / seq / f"{name}.npz"))
                for name in ("stage2_fit", "temporal_fit", "emp_fit")}
        fits |= {f"stage2_window_{w}": smooth_fit(fits["stage2_fit"], w) for w in HARDER}
        image = image_evidence(sim.out / "P0" / seq, ref)
        results = evaluate_fits(ref, fits, BodyModel, image.release.T_cam_world, image)
        model = BodyModel(fits["stage2_fit"].gender)
        for name, fit in fits.items():
            zero = np.zeros_like(fit.trans)
            body = numpy_forward(model, zero, fit.poses_body, zero, fit.betas)["joints"]  # root and path removed
            out[seq, name] = (pooled(results["accuracy", name]) | pooled(results["image", name])
                              | {"jitter_body": (M.jitter(body), 0.0)})
    return out


@pytest.mark.parametrize("seq", [STUDIO, MOVING])
def test_the_refinement_smooths_without_losing_the_body_or_the_image(refined, seq):
    """Against stage 2 on the same frames: both jitters within the ground truth's own + 3.5 and at
    most 60 % of stage 2's (the paper's stage 3 lowers it by 41 %); MPJPE-PA and MPJAE-PA no worse
    than stage 2's beyond a tenth of the paper's SD (0.75 mm, 0.3°); the body pose's own jitter (root
    and path removed) not raised; the 2D alignment no worse by more than 0.1 px, the silhouette IoU
    no lower by more than 0.5 points."""
    s2 = refined[seq, "stage2_fit"]
    for name in ("temporal_fit", "emp_fit"):
        fit = refined[seq, name]
        assert fit["jitter_body"][0] <= s2["jitter_body"][0], name
        for jitter in ("jitter_no_trans", "jitter_trans"):
            assert fit[jitter][0] <= fit[f"{jitter}_gt"][0] + 3.5, (name, jitter)
            assert fit[jitter][0] <= 0.6 * s2[jitter][0], (name, jitter)
        assert fit["mpjpe_pa_mm"][0] <= s2["mpjpe_pa_mm"][0] + 0.75, name
        assert fit["mpjae_pa_deg"][0] <= s2["mpjae_pa_deg"][0] + 0.3, name
        assert fit["align_px"][0] <= s2["align_px"][0] + 0.1, name
        assert fit["iou_pct"][0] >= s2["iou_pct"][0] - 0.5, name


@pytest.mark.parametrize("seq", [STUDIO, MOVING])
def test_smoothing_stage2_down_to_emps_jitter_loses_the_body_and_the_image(refined, seq):
    """The paper's supplementary: stage 2 smoothed (Savitzky-Golay) until its jitter is EMP's is
    worse than EMP in MPJPE-PA (by over 2 mm) and in the 2D alignment."""
    emp = refined[seq, "emp_fit"]
    window = next(w for w in HARDER if refined[seq, f"stage2_window_{w}"]["jitter_no_trans"][0]
                  <= emp["jitter_no_trans"][0])
    smoothed = refined[seq, f"stage2_window_{window}"]
    assert smoothed["mpjpe_pa_mm"][0] > emp["mpjpe_pa_mm"][0] + 2.0
    assert smoothed["align_px"][0] > emp["align_px"][0]


def test_the_refinement_reports_its_weight_and_passes_its_checks(pipeline):
    _, _, events = pipeline
    for key in KEYS:
        meta = events["temporal_fit", key]
        assert meta["jerk_weight"].value == pytest.approx(jerk_weight(TemporalConfig(), Stage2Config()))
        assert meta["failed_blocking_checks"].value == "none"
        assert 0 < meta["trans_correction_mm"].value < 50  # stage 3's own leash on the root (5 cm)
