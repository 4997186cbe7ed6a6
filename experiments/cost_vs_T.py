# noqa: N999 (the figure keeps the paper's symbol T in its name)
"""Figure: average LQR cost per cycle vs the transmission time T (paper Fig. "LQR vs T").

    python -m experiments.cost_vs_T [--quick] [--out DIR] [--seed 0]

T ∈ {0.5, 0.75, 1, 1.5, 2} ms (the CSV column `T` is in seconds; --quick: {0.75, 1.5})
at B_max = 50 kHz; schemes as cost_vs_bmax. Writes cost_vs_T.{csv,png,json} to DIR
(runs/cost_vs_T).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import common

NAME = "cost_vs_T"
T_MS = (0.5, 0.75, 1.0, 1.5, 2.0)
QUICK_T_MS = (0.75, 1.5)
SPEC = common.SweepSpec(
    axes={"T": tuple(t * 1e-3 for t in T_MS)}, quick={"T": tuple(t * 1e-3 for t in QUICK_T_MS)}
)
FIGURE = common.CostFigure(
    name=NAME,
    description="LQR cost vs transmission time (B_max 50 kHz)",
    spec=SPEC,
    x="T",
    xlabel="transmission time $T$ (ms)",
    x_transform=lambda v: v * 1e3,
    table_label="T ms",
)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    return common.run_cost_figure(FIGURE, argv)


if __name__ == "__main__":
    main()
