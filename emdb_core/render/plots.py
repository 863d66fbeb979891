"""Plots for materialisation metadata and the README (PNG bytes), drawn with matplotlib (figures
made directly, no pyplot state, so any thread or process may draw): every axis labelled with its
unit, the series of one plot on one shared scale (a log scale where they span orders of magnitude)."""

from __future__ import annotations

import io

import numpy as np
from matplotlib.figure import Figure

Series = tuple[np.ndarray, np.ndarray, str]  # x, y, label
GROUND_TRUTH = "ground truth"  # labels starting with it are drawn in black
DPI = 100


def _axes(size: tuple[float, float]):
    fig = Figure(figsize=size)
    return fig, fig.subplots()


def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    return buf.getvalue()


def _colour(label: str, k: int) -> str:
    return "black" if label.startswith(GROUND_TRUTH) else f"C{k}"


def line_plot_png(series: list[Series], title: str, x_label: str, y_label: str, log_y: bool = False,
                  size: tuple[float, float] = (6.4, 2.6)) -> bytes:
    """Series on shared axes; ``log_y`` puts y on a log scale (symmetric-log where a value is
    not positive). No series (nothing varied): empty axes that say so."""
    fig, ax = _axes(size)
    if not series:
        ax.text(0.5, 0.5, "no series to draw", ha="center", va="center", transform=ax.transAxes)
    for k, (x, y, label) in enumerate(series):
        ax.plot(x, y, lw=1.0, label=label, color=_colour(label, k))
    if log_y:
        positive = all(np.all(np.asarray(y) > 0) for _, y, _ in series)
        ax.set_yscale("log" if positive else "symlog")
    ax.set(title=title, xlabel=x_label, ylabel=y_label)
    ax.grid(alpha=0.3)
    if series:
        ax.legend(fontsize=7, ncol=min(len(series), 4), loc="best")
    return _png(fig)


def twin_plot_png(left: Series, right: Series, title: str, x_label: str, left_label: str, right_label: str,
                  size: tuple[float, float] = (6.4, 2.6)) -> bytes:
    """Two signals of different units on one x axis, each with its own labelled y axis."""
    fig, ax = _axes(size)
    other = ax.twinx()
    for k, (axis, (x, y, label), unit) in enumerate(((ax, left, left_label), (other, right, right_label))):
        axis.plot(x, y, lw=1.0, color=f"C{k}", label=label)
        axis.set_ylabel(unit, color=f"C{k}")
    ax.set(title=title, xlabel=x_label)
    ax.grid(alpha=0.3)
    fig.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0, 1), bbox_transform=ax.transAxes)
    return _png(fig)


def histogram_png(values: np.ndarray, bins: int, title: str, x_label: str) -> bytes:
    """Histogram of ``values`` with the count on each bar."""
    fig, ax = _axes((4.8, 2.6))
    counts, _, bars = ax.hist(values, bins=bins, color="C0", edgecolor="white")
    ax.bar_label(bars, labels=[str(int(c)) for c in counts], fontsize=7)
    ax.set(title=title, xlabel=x_label, ylabel="count")
    return _png(fig)


def top_down_png(paths: list[tuple[np.ndarray, str]], title: str, axes: tuple[str, str] = ("x [m]", "z [m]")) -> bytes:
    """Ground-plane trajectories (T, 2) [m] seen from above on one equal-aspect scale; each path
    starts with a dot."""
    fig, ax = _axes((4.0, 4.0))
    for k, (p, label) in enumerate(paths):
        p = np.asarray(p, float)
        ax.plot(p[:, 0], p[:, 1], lw=1.0, label=label, color=_colour(label, k))
        ax.plot(p[0, 0], p[0, 1], "o", ms=3, color=_colour(label, k))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set(title=title, xlabel=axes[0], ylabel=axes[1])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _png(fig)
