"""Figure: average LQR cost per cycle vs the bandwidth budget B_max (paper Fig. "LQR vs B").

    python -m experiments.cost_vs_bmax [--quick] [--out DIR] [--seed 0] [--chunk-size N]

B_max ∈ {20, 30, 40, 50, 60, 80, 100} kHz (--quick: {40, 80}); schemes drl, equal,
sensing, communication, greedy, full (`sweeps.COST_SCHEMES`), all evaluated on the same
draws; log y axis. Full mode: 3 PPO seeds × 4e5 steps per point ("tuned" preset),
1000 evaluation episodes. Writes cost_vs_bmax.{csv,png,json} to DIR (runs/cost_vs_bmax);
state_input_cost.py and throughput.py reuse this sweep's chunks when they are beside it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import figures, setup, sweeps

NAME = "cost_vs_bmax"
B_MAX = tuple(k * 1e3 for k in (20, 30, 40, 50, 60, 80, 100))
QUICK_B_MAX = (40e3, 80e3)
SPEC = sweeps.SweepSpec(axes={"B_max": B_MAX}, quick={"B_max": QUICK_B_MAX})
FIGURE = figures.CostFigure(
    name=NAME, description="LQR cost vs bandwidth budget", spec=SPEC, **figures.B_MAX_AXIS
)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu()
    return figures.run_cost_figure(FIGURE, argv)


if __name__ == "__main__":
    main()
