"""Drawing of the figures with `matplotlib.figure.Figure` (no pyplot, no global backend):
one line per scheme with 95% CI error bars, CI bands for training curves, PNG output."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import ScalarFormatter

from sc3jax.files import atomic_target

LABELS = {
    "drl": "DRL (PPO)",
    "apg": "APG (analytic gradients)",
    "equal": "Equal",
    "sensing": "Sensing-based",
    "communication": "Communication-based",
    "greedy": "Greedy (myopic)",
    "mpc": "MPC (receding horizon)",
    "prescient": "Prescient (non-causal bound)",
    "full": "Full bandwidth (reference)",
    "scheduling": "DRL scheduling",
}
MARKERS = dict(zip(LABELS, "ohs^vDPXx*", strict=True))
#: Size of a one-panel figure, inches (two panels: twice as wide, less a margin).
ONE_PANEL = (6, 4.2)
TWO_PANELS = (11, 4.2)


def new_figure(figsize: tuple[float, float] = ONE_PANEL, ncols: int = 1) -> tuple[Figure, Any]:
    """A figure and its axes (an array of `ncols` axes when ncols > 1)."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(1, ncols)


def draw_lines(
    ax: Any,
    rows: Sequence[dict],
    x: str,
    y: str,
    *,
    x_transform: Callable[[float], float] = float,
    group: str = "scheme",
    err: str | None = "cost_ci95",
    linestyle: str = "-",
    label_suffix: str = "",
    labels: dict[str, str] | None = None,
    markers: dict[str, str] | None = None,
) -> None:
    """One line per `group` value (sorted by x), with error bars from column `err`."""
    labels = {**LABELS, **(labels or {})}
    markers = {**MARKERS, **(markers or {})}
    for g in dict.fromkeys(r[group] for r in rows):
        pts = sorted((r for r in rows if r[group] == g), key=lambda r: float(r[x]))
        xs = [x_transform(float(r[x])) for r in pts]
        ys = [float(r[y]) for r in pts]
        es = [float(r[err]) for r in pts] if err else None
        label = labels.get(str(g), str(g)) + label_suffix
        ax.errorbar(xs, ys, yerr=es, marker=markers.get(str(g), "o"), capsize=3, label=label,
                    linestyle=linestyle, markersize=5)  # fmt: skip


def draw_band(
    ax: Any, xs: Sequence[float], mean: Any, ci: Any, label: str, color: Any = None
) -> None:
    """A mean line with a shaded mean ± ci band in its colour (default: the next one)."""
    mean, ci = np.asarray(mean, float), np.asarray(ci, float)
    (line,) = ax.plot(xs, mean, **({} if color is None else {"color": color}), lw=1.4, label=label)
    ax.fill_between(xs, mean - ci, mean + ci, color=line.get_color(), alpha=0.25, lw=0)


def plot_lines(
    rows: Sequence[dict],
    x: str,
    y: str,
    path: Path,
    *,
    xlabel: str,
    ylabel: str,
    title: str = "",
    x_transform: Callable[[float], float] = float,
    logy: bool = False,
    logx: bool = False,
    group: str = "scheme",
    err: str | None = "cost_ci95",
    labels: dict[str, str] | None = None,
    markers: dict[str, str] | None = None,
) -> None:
    """One line per `group` value with error bars (95% CI) — the paper's figure style."""
    fig, ax = new_figure()
    draw_lines(ax, rows, x, y, x_transform=x_transform, group=group, err=err, labels=labels,
               markers=markers)  # fmt: skip
    finish_axes(ax, xlabel, ylabel, title, logx=logx, logy=logy)
    save(fig, path)


def gap_rows(rows: Sequence[dict], x: str, reference: str = "prescient") -> list[dict]:
    """Rows of every other scheme with `gap` = cost / reference cost − 1 at the same x
    (the gap to the bound), and its CI from the scheme's own cost CI."""
    ref = {r[x]: r for r in rows if r["scheme"] == reference}
    out = []
    for r in rows:
        b = ref.get(r[x])
        if r["scheme"] != reference and b is not None and b["cost_mean"] > 0:
            gap = r["cost_mean"] / b["cost_mean"] - 1
            out.append({**r, "gap": gap, "gap_ci95": r["cost_ci95"] / b["cost_mean"]})
    return out


def plot_gap(
    rows: Sequence[dict], x: str, path: Path, *, xlabel: str, title: str = "",
    x_transform: Callable[[float], float] = float, logx: bool = False,
) -> None:  # fmt: skip
    """Every scheme's relative gap to the `prescient` bound vs `x` (log y)."""
    fig, ax = new_figure()
    gaps = [r for r in gap_rows(rows, x) if r["scheme"] != "full"]
    draw_lines(ax, gaps, x, "gap", x_transform=x_transform, err="gap_ci95")
    finish_axes(ax, xlabel, "cost / prescient cost − 1", title, logx=logx, logy=True)
    save(fig, path)


def finish_axes(
    ax: Any, xlabel: str, ylabel: str, title: str = "", *, logx: bool = False, logy: bool = False
) -> None:
    """Axis labels, log scales, title, grid and legend."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if logx:
        ax.set_xscale("log")
    elif isinstance(ax.xaxis.get_major_formatter(), ScalarFormatter):
        # env steps up to 4e5: a "1e5" offset instead of run-together tick labels
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    if logy:
        ax.set_yscale("log")
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3, which="both" if logy else "major")
    ax.legend(fontsize=8)


def save(fig: Figure, path: Path) -> None:
    """Tight layout, then the PNG at 130 dpi."""
    fig.tight_layout()
    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=130)


def plot_shares(
    rows: Sequence[dict],
    path: Path,
    *,
    x: str,
    group: str,
    labels: dict[str, str],
    num_sensors: int,
    xlabel: str,
    title: str,
    logx: bool = False,
    reference: tuple[float, str] | None = None,
) -> None:
    """DRL share of sensor 1 (`share_0` ± `share_0_ci95`) vs `x`, one line per `group`
    value, with the equal share 1/K and an optional vertical (x, label) marker."""
    fig, ax = new_figure()
    draw_lines(ax, rows, x, "share_0", group=group, err="share_0_ci95", labels=labels,
               markers=dict(zip(labels, "os^vD", strict=False)))  # fmt: skip
    K = num_sensors
    ax.axhline(1 / K, color="gray", ls=":", lw=1, label=f"equal share 1/K = {1 / K:g}")
    if reference is not None:
        ax.axvline(reference[0], color="gray", ls="--", lw=0.8, label=reference[1])
    top = max((float(r["share_0"]) + float(r["share_0_ci95"]) for r in rows), default=0.0)
    ax.set_ylim(0, min(1.0, max(0.5, 1.15 * top)))
    finish_axes(ax, xlabel, "DRL bandwidth share of sensor 1, $B_1 / B_{max}$", title, logx=logx)
    save(fig, path)
