"""The paper's tables as Markdown, our pooled figures beside the paper's.

Methods are named by their asset (``stage1_fit``, ``stage2_fit``, ...) or, for external
predictions, by their folder; ``LABELS`` gives the paper's row names.
"""

from __future__ import annotations

from emdb_core.evaluation.predictions import HYBRIK

Pooled = dict[str, tuple[float, float]]  # metric -> (mean, std)

LABELS = {"stage1_fit": "Stage 1", "stage2_fit_no_rec": "Stage 2 (no E*_rec)",
          "stage2_fit_no_prior": "Stage 2 (no E_prior)", "stage2_fit": "Stage 2",
          "stage2_smoothed": "Stage 2, smoothed (no paper row)", "stage3_fit": "Stage 3 (after E_S3)",
          "emp_fit": "Stage 3 (EMP)"}

TABLE1_METRICS = [("mpjpe_pa_mm", "MPJPE-PA [mm]"), ("mpjae_pa_deg", "MPJAE-PA [deg]"), ("jitter", "Jitter [10 m/s³]")]
TABLE1_PAPER = {
    "stage1_fit": ((26.0, 8.6), (10.9, 3.1), (6.0, 2.9)),
    "stage2_fit_no_rec": ((31.6, 14.1), (12.7, 4.5), (26.8, 3.7)),
    "stage2_fit_no_prior": ((35.4, 14.2), (11.6, 3.9), (23.0, 3.3)),
    "stage2_fit": ((23.7, 7.5), (10.5, 3.0), (21.7, 3.7)),
    "stage3_fit": ((23.5, 7.6), (10.6, 3.1), (12.7, 2.5)),
    "emp_fit": ((23.4, 7.5), (10.6, 3.1), (3.5, 1.0)),
}

TABLE3_METRICS = [("mpjpe_mm", "MPJPE [mm]"), ("mpjpe_pa_mm", "MPJPE-PA [mm]"), ("mve_mm", "MVE [mm]"),
                  ("mve_pa_mm", "MVE-PA [mm]"), ("mpjae_deg", "MPJAE [deg]"), ("mpjae_pa_deg", "MPJAE-PA [deg]"),
                  ("jitter", "Jitter [10 m/s³]")]
TABLE3_PAPER = {HYBRIK: ((103.0, 44.3), (65.6, 33.3), (122.2, 50.5), (80.4, 39.1), (24.5, 11.3), (23.1, 11.1),
                         (49.2, 18.5))}

GLOBAL_METRICS = [("g_mpjpe_mm", "G-MPJPE [mm]"), ("g_mve_mm", "G-MVE [mm]"), ("g_accel_m_s2", "G-accel [m/s²]"),
                  ("w_mpjpe100_mm", "W-MPJPE100 [mm]"), ("wa_mpjpe100_mm", "WA-MPJPE100 [mm]"),
                  ("rte_percent", "RTE [%]"), ("foot_sliding_mm", "Foot sliding [mm]"),
                  ("root_error_mm", "Root traj. error [mm]"), ("drift_percent", "Loop drift [%]")]
GLOBAL_PAPER = {"GLAMR (paper, EMDB2)": {"g_mpjpe_mm": (3193.0, None), "g_mve_mm": (3203.0, None)},
                "EMP (paper, root vs MVS)": {"root_error_mm": (51.0, 32.0)}}


def _cell(v: tuple[float, float | None] | None) -> str:
    if v is None:
        return "–"
    return f"{v[0]:.1f}" if v[1] is None else f"{v[0]:.1f} ± {v[1]:.1f}"


def paper_table(title: str, metrics: list[tuple[str, str]], ours: dict[str, Pooled],
                paper: dict[str, tuple[tuple[float, float], ...]], footer: str = "") -> str:
    """Rows: each of our methods (paper figures beside it where the paper has that row), then the
    paper's rows we have no counterpart for."""
    header = ["method"] + [f"{label} ours" for _, label in metrics] + [f"{label} paper" for _, label in metrics]
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method, pooled in ours.items():
        ref = paper.get(method)
        cells = [_cell(pooled.get(k)) for k, _ in metrics] + [
            _cell(ref[i]) if ref else "–" for i in range(len(metrics))
        ]
        lines.append(f"| {LABELS.get(method, method)} | " + " | ".join(cells) + " |")
    for method, ref in paper.items():
        if method not in ours:
            cells = ["–"] * len(metrics) + [_cell(r) for r in ref]
            lines.append(f"| {LABELS.get(method, method)} (paper) | " + " | ".join(cells) + " |")
    return "\n".join(lines + ([""] + [footer] if footer else [])) + "\n"


def global_table(title: str, ours: dict[str, Pooled], footer: str = "") -> str:
    """EMDB2 table; the paper reports GLAMR's G-MPJPE/G-MVE and EMP's root error only."""
    header = ["method"] + [label for _, label in GLOBAL_METRICS]
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method, pooled in ours.items():
        lines.append(
            f"| {LABELS.get(method, method)} | " + " | ".join(_cell(pooled.get(k)) for k, _ in GLOBAL_METRICS) + " |"
        )
    for name, figures in GLOBAL_PAPER.items():
        lines.append(f"| {name} | " + " | ".join(_cell(figures.get(k)) for k, _ in GLOBAL_METRICS) + " |")
    return "\n".join(lines + ([""] + [footer] if footer else [])) + "\n"
