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

from experiments import common, cost_vs_bmax

NAME = "throughput"
SPEC = cost_vs_bmax.SPEC  # the same sweep (its chunks are reused)
DESCRIPTION = "Sum throughput vs bandwidth budget"


def draw(rows: list[dict], path: Path, b: dict[str, Any]) -> None:
    common.plot_lines(rows, "B_max", "throughput", path, xlabel=cost_vs_bmax.FIGURE.xlabel,
                      ylabel="average sum throughput Σ_k D_k (bits per cycle)",
                      title=f"{DESCRIPTION} ({b['episodes']} episodes, DRL: {b['seeds']} "
                            f"seed(s) × {b['total_steps']:,} steps)",
                      x_transform=cost_vs_bmax.FIGURE.x_transform, err=None)  # fmt: skip


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    return cost_vs_bmax.run_derived_figure(NAME, DESCRIPTION, ("throughput",), draw, argv)


if __name__ == "__main__":
    main()
