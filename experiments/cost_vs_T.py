# noqa: N999 (the figure keeps the paper's symbol T in its name)
"""Figure: average LQR cost per cycle vs the transmission time T (paper Fig. "LQR vs T").

    python -m experiments.cost_vs_T [--quick] [--out DIR] [--seed 0]

T ∈ {0.5, 0.6, 0.75, 1, 1.25, 1.5, 2} ms (the CSV column `T` is in seconds; --quick:
{0.75, 1.5}) at B_max = 50 kHz; schemes as cost_vs_bmax. Measured with the baselines
(1000 episodes): at 0.5 ms every baseline diverges often (communication 30%, greedy 47%,
equal and sensing ~100%), at 0.75 ms equal and sensing still do (27%, 41%), from 1 ms
on none; communication beats sensing up to 0.75 ms, sensing wins above.
Writes cost_vs_T.{csv,png,json} to DIR (runs/cost_vs_T).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import common

NAME = "cost_vs_T"
T_MS = (0.5, 0.6, 0.75, 1.0, 1.25, 1.5, 2.0)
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
