"""Figure: average sum throughput Σ_k D_k (bits per control cycle) vs B_max (paper Fig.
"DR vs B").

    python -m experiments.throughput [--quick] [--out DIR] [--seed 0]

Same grid, schemes and budgets as cost_vs_bmax, and it reads that sweep's chunks when
cost_vs_bmax's output directory is beside DIR (see state_input_cost). `full` gives every
sensor all of B_max (not feasible: a reference). No error bars (the sweep summary has a CI
for the cost only). Writes throughput.{csv,png,json} to DIR (runs/throughput).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from experiments import cost_vs_bmax, figures, plotting, setup

NAME = "throughput"
SOURCE = cost_vs_bmax.FIGURE  # the same sweep (its chunks are reused)
SPEC = SOURCE.spec
DESCRIPTION = "Sum throughput vs bandwidth budget"


def draw(rows: list[dict], path: Path, b: dict[str, Any]) -> None:
    plotting.plot_lines(rows, SOURCE.x, "throughput", path, xlabel=SOURCE.xlabel,
                        ylabel="average sum throughput Σ_k D_k (bits per cycle)",
                        title=f"{DESCRIPTION} ({figures.budget_note(b)})",
                        x_transform=SOURCE.x_transform, err=None)  # fmt: skip


FIGURE = figures.DerivedFigure(NAME, DESCRIPTION, SOURCE, ("throughput",), draw)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu()
    return figures.run_derived_figure(FIGURE, argv)


if __name__ == "__main__":
    main()
