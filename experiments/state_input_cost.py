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

import matplotlib.pyplot as plt

from experiments import common, cost_vs_bmax

NAME = "state_input_cost"
SPEC = cost_vs_bmax.SPEC  # the same sweep (its chunks are reused)
DESCRIPTION = "State and input cost vs bandwidth budget"


def draw(rows: list[dict], path: Path, b: dict[str, Any]) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, metric, label in (
        (axes[0], "state_cost", "average state cost $x^T Q x$ per cycle"),
        (axes[1], "input_cost", "average input cost $u^T R u$ per cycle"),
    ):
        common.draw_lines(ax, rows, "B_max", metric, x_transform=cost_vs_bmax.FIGURE.x_transform,
                          err=None)  # fmt: skip
        common.finish_axes(ax, cost_vs_bmax.FIGURE.xlabel, label, logy=True)
    fig.suptitle(f"{DESCRIPTION} ({b['episodes']} episodes, DRL: {b['seeds']} seed(s) × "
                 f"{b['total_steps']:,} steps; no CI: total-cost CI in cost_vs_bmax)",
                 fontsize=10)  # fmt: skip
    common.save(fig, path)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    return cost_vs_bmax.run_derived_figure(NAME, DESCRIPTION, ("state_cost", "input_cost"),
                                           draw, argv)  # fmt: skip


if __name__ == "__main__":
    main()
