"""Figure: average LQR cost per cycle vs the transmit power p (paper Fig. "LQR vs p").

    python -m experiments.cost_vs_power [--quick] [--out DIR] [--seed 0]

p ∈ {-19, -16, -13, -10, -7, -4, -1} dBW for every sensor (axis `p_dbw`; -10 dBW = 0.1 W
is the default; --quick: {-13, -7}) at B_max = 50 kHz; schemes as cost_vs_bmax. At low
power the baselines diverge often and communication-based allocation beats
sensing-based; sensing wins at high power (measured costs and the crossing point
against the paper's: README "Results").
Writes cost_vs_power.{csv,png,json} to DIR (runs/cost_vs_power).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import figures, setup, sweeps

NAME = "cost_vs_power"
P_DBW = (-19.0, -16.0, -13.0, -10.0, -7.0, -4.0, -1.0)
QUICK_P_DBW = (-13.0, -7.0)
SPEC = sweeps.SweepSpec(axes={"p_dbw": P_DBW}, quick={"p_dbw": QUICK_P_DBW})
FIGURE = figures.CostFigure(
    name=NAME,
    description="LQR cost vs transmit power (B_max 50 kHz)",
    spec=SPEC,
    x="p_dbw",
    xlabel="transmit power $p$ (dBW)",
    table_label="p dBW",
)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu()
    return figures.run_cost_figure(FIGURE, argv)


if __name__ == "__main__":
    main()
