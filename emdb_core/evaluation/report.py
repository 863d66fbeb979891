"""The paper's tables as Markdown, our pooled figures beside the paper's.

Methods are named by their asset (``stage1_fit``, ``stage2_fit``, ...) or, for external
predictions, by their folder; ``LABELS`` gives the paper's row names.
"""

from __future__ import annotations

from emdb_core.evaluation.predictions import HYBRIK
from emdb_core.evaluation.protocols import pooled, pooled_percentile
from emdb_core.evaluation.results_table import Results

Pooled = dict[str, tuple[float, float]]  # metric -> (mean, std)

GROUND_TRUTH = "ground_truth"  # the row of the truth's own jitters
LABELS = {"stage1_fit": "Stage 1", "stage2_fit_no_rec": "Stage 2 (no E*_rec)",
          "stage2_fit_no_prior": "Stage 2 (no E_prior)", "stage2_fit": "Stage 2",
          "stage2_smoothed": "Stage 2, smoothed (no paper row)", "stage3_fit": "Stage 3 (after E_S3)",
          "temporal_fit": "Stage 2, refined over time (no paper row)", "emp_fit": "EMP (released)",
          GROUND_TRUTH: "ground truth (the motion itself)"}

# Both jitter conventions (docs/metrics.md): the paper's figures are in the one without the
# translation (the EMDB evaluation engine's), so they stand beside that column only.
JITTER_METRICS = [("jitter_no_trans", "Jitter, no transl. [10 m/s³]"),
                  ("jitter_trans", "Jitter, with transl. [10 m/s³]")]
# How a world fit lines up with the image through the release's camera (image_alignment.py); the
# paper has no figures for these
IMAGE_METRICS = [("align_px", "2D align. [px]"), ("align_px_p95", "2D align. p95 [px]"), ("iou_pct", "IoU [%]")]
# The root trajectory after one rigid alignment; the paper gives it for EMP only (5.1 ± 3.2 cm)
ROOT_METRIC = ("root_error_mm", "Root traj. [mm]")
TABLE1_METRICS = [("mpjpe_pa_mm", "MPJPE-PA [mm]"), ("mpjae_pa_deg", "MPJAE-PA [deg]"), *JITTER_METRICS,
                  ROOT_METRIC, *IMAGE_METRICS]
_NO_IMAGE = (None,) * len(IMAGE_METRICS)
TABLE1_PAPER = {
    "stage1_fit": ((26.0, 8.6), (10.9, 3.1), (6.0, 2.9), None, None, *_NO_IMAGE),
    "stage2_fit_no_rec": ((31.6, 14.1), (12.7, 4.5), (26.8, 3.7), None, None, *_NO_IMAGE),
    "stage2_fit_no_prior": ((35.4, 14.2), (11.6, 3.9), (23.0, 3.3), None, None, *_NO_IMAGE),
    "stage2_fit": ((23.7, 7.5), (10.5, 3.0), (21.7, 3.7), None, None, *_NO_IMAGE),
    "stage3_fit": ((23.5, 7.6), (10.6, 3.1), (12.7, 2.5), None, None, *_NO_IMAGE),
    "emp_fit": ((23.4, 7.5), (10.6, 3.1), (3.5, 1.0), None, (51.0, 32.0), *_NO_IMAGE),
}

TABLE3_METRICS = [("mpjpe_mm", "MPJPE [mm]"), ("mpjpe_pa_mm", "MPJPE-PA [mm]"), ("mve_mm", "MVE [mm]"),
                  ("mve_pa_mm", "MVE-PA [mm]"), ("mpjae_deg", "MPJAE [deg]"), ("mpjae_pa_deg", "MPJAE-PA [deg]"),
                  *JITTER_METRICS]
TABLE3_PAPER = {HYBRIK: ((103.0, 44.3), (65.6, 33.3), (122.2, 50.5), (80.4, 39.1), (24.5, 11.3), (23.1, 11.1),
                         (49.2, 18.5), None)}

GLOBAL_METRICS = [("g_mpjpe_mm", "G-MPJPE [mm]"), ("g_mve_mm", "G-MVE [mm]"), ("g_accel_m_s2", "G-accel [m/s²]"),
                  ("w_mpjpe100_mm", "W-MPJPE100 [mm]"), ("wa_mpjpe100_mm", "WA-MPJPE100 [mm]"),
                  ("rte_percent", "RTE [%]"), ("foot_sliding_mm", "Foot sliding [mm]"),
                  ("root_error_mm", "Root traj. error [mm]"), ("drift_percent", "Loop drift [%]")]
GLOBAL_PAPER = {"GLAMR (paper, EMDB2)": {"g_mpjpe_mm": (3193.0, None), "g_mve_mm": (3203.0, None)},
                "EMP (paper, root vs MVS)": {"root_error_mm": (51.0, 32.0)}}


def table1_rows(results: Results, methods: list[str]) -> dict[str, Pooled]:
    """Each method's Table 1 figures: the accuracy protocol pooled, with the image protocol's
    (where the method has it: world fits) and its 2D alignment's 95th percentile."""
    ours: dict[str, Pooled] = {}
    for m in methods:
        if ("accuracy", m) not in results:
            continue
        ours[m] = pooled(results["accuracy", m])
        if ("image", m) in results:
            ours[m] |= pooled(results["image", m])
            ours[m]["align_px_p95"] = (pooled_percentile(results["image", m], "align_px", 95), None)
    return ours


def with_ground_truth(ours: dict[str, Pooled]) -> dict[str, Pooled]:
    """``ours`` plus a :data:`GROUND_TRUTH` row: the truth's own jitters (``jitter_*_gt``, the same
    for every fit of the same frames), taken from the first method."""
    if not ours:
        return ours
    first = next(iter(ours.values()))
    return ours | {GROUND_TRUTH: {k: first[f"{k}_gt"] for k, _ in JITTER_METRICS if f"{k}_gt" in first}}


def _cell(v: tuple[float, float | None] | None) -> str:
    if v is None:
        return "–"
    return f"{v[0]:.1f}" if v[1] is None else f"{v[0]:.1f} ± {v[1]:.1f}"


def paper_table(title: str, metrics: list[tuple[str, str]], ours: dict[str, Pooled],
                paper: dict[str, tuple[tuple[float, float] | None, ...]], footer: str = "") -> str:
    """Rows: each of our methods (paper figures beside it where the paper has that row), then the
    paper's rows we have no counterpart for. A paper column only for metrics the paper reports."""
    reported = [i for i in range(len(metrics)) if any(ref[i] is not None for ref in paper.values())]
    header = ["method"] + [f"{label} ours" for _, label in metrics] + [f"{metrics[i][1]} paper" for i in reported]
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method, figures in ours.items():
        ref = paper.get(method)
        cells = [_cell(figures.get(k)) for k, _ in metrics] + [_cell(ref[i]) if ref else "–" for i in reported]
        lines.append(f"| {LABELS.get(method, method)} | " + " | ".join(cells) + " |")
    for method, ref in paper.items():
        if method not in ours:
            cells = ["–"] * len(metrics) + [_cell(ref[i]) for i in reported]
            lines.append(f"| {LABELS.get(method, method)} (paper) | " + " | ".join(cells) + " |")
    return "\n".join(lines + ([""] + [footer] if footer else [])) + "\n"


def global_table(title: str, ours: dict[str, Pooled], footer: str = "") -> str:
    """EMDB2 table; the paper reports GLAMR's G-MPJPE/G-MVE and EMP's root error only."""
    header = ["method"] + [label for _, label in GLOBAL_METRICS]
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method, figures in ours.items():
        lines.append(
            f"| {LABELS.get(method, method)} | " + " | ".join(_cell(figures.get(k)) for k, _ in GLOBAL_METRICS) + " |"
        )
    for name, figures in GLOBAL_PAPER.items():
        lines.append(f"| {name} | " + " | ".join(_cell(figures.get(k)) for k, _ in GLOBAL_METRICS) + " |")
    return "\n".join(lines + ([""] + [footer] if footer else [])) + "\n"
