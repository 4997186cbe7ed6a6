"""Figure: average LQR cost per cycle vs the transmit power p (paper Fig. "LQR vs p").

    python -m experiments.cost_vs_power [--quick] [--out DIR] [--seed 0]

p ∈ {-19, -16, -13, -10, -7, -4, -1} dBW for every sensor (axis `p_dbw`; -10 dBW = 0.1 W
is the default; --quick: {-13, -7}) at B_max = 50 kHz; schemes as cost_vs_bmax.
Measured with the baselines (1000 episodes): at -16 dBW sensing diverges in 72% of the
episodes and equal in 10%; communication beats sensing up to about -13 dBW, sensing
wins above (the paper: up to -2 dBW). Writes
cost_vs_power.{csv,png,json} to DIR (runs/cost_vs_power).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import common

NAME = "cost_vs_power"
P_DBW = (-19.0, -16.0, -13.0, -10.0, -7.0, -4.0, -1.0)
QUICK_P_DBW = (-13.0, -7.0)
SPEC = common.SweepSpec(axes={"p_dbw": P_DBW}, quick={"p_dbw": QUICK_P_DBW})
FIGURE = common.CostFigure(
    name=NAME,
    description="LQR cost vs transmit power (B_max 50 kHz)",
    spec=SPEC,
    x="p_dbw",
    xlabel="transmit power $p$ (dBW)",
    table_label="p dBW",
)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    return common.run_cost_figure(FIGURE, argv)


if __name__ == "__main__":
    main()
