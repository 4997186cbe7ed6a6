"""Figure: average state cost x^T Q x and input cost u^T R u per cycle vs B_max (paper
Figs. "SC vs B" and "IC vs B"), two panels.

    python -m experiments.state_input_cost [--quick] [--out DIR] [--seed 0]

Same grid, schemes and budgets as cost_vs_bmax; when cost_vs_bmax's output directory
is beside DIR (e.g. runs/cost_vs_bmax next to runs/state_input_cost) and holds a sweep
with the same settings, its chunks are read instead of training again. The sweep summary
carries a 95% CI for the total cost only, so these panels have no error bars (state and
input cost are positively correlated parts of it; see cost_vs_bmax for the CI).
Writes state_input_cost.{csv,png,json} to DIR (runs/state_input_cost).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from experiments import cost_vs_bmax, figures, plotting, setup

NAME = "state_input_cost"
SOURCE = cost_vs_bmax.FIGURE  # the same sweep (its chunks are reused)
SPEC = SOURCE.spec
DESCRIPTION = "State and input cost vs bandwidth budget"


def draw(rows: list[dict], path: Path, b: dict[str, Any]) -> None:
    fig, axes = plotting.new_figure(plotting.TWO_PANELS, ncols=2)
    for ax, metric, label in (
        (axes[0], "state_cost", "average state cost $x^T Q x$ per cycle"),
        (axes[1], "input_cost", "average input cost $u^T R u$ per cycle"),
    ):
        plotting.draw_lines(ax, rows, SOURCE.x, metric, x_transform=SOURCE.x_transform, err=None)
        plotting.finish_axes(ax, SOURCE.xlabel, label, logy=True)
    fig.suptitle(f"{DESCRIPTION} ({figures.budget_note(b)}; no CI: total-cost CI in "
                 "cost_vs_bmax)", fontsize=10)  # fmt: skip
    plotting.save(fig, path)


FIGURE = figures.DerivedFigure(NAME, DESCRIPTION, SOURCE, ("state_cost", "input_cost"), draw)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu()
    return figures.run_derived_figure(FIGURE, argv)


if __name__ == "__main__":
    main()
