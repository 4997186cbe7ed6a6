"""Figure: average LQR cost per cycle vs B_max with K = n = 10 sensors (paper Fig. "K=10").

    python -m experiments.k10 [--quick] [--out DIR] [--seed 0]

System `k10` (K = n = m = 10, Φ with N(0, 1) entries scaled to spectral radius 1.1,
Γ = C = V = I; see sc3jax.loop.scenario.paper_scenario), B_max ∈ {10, 20, 30, 50, 75,
100, 150, 200} kHz (--quick: {20, 100}); schemes as cost_vs_bmax, log y. The range
reaches down to 10 kHz because this system (spectral radius 1.1, V = I) is easier than
the four-sensor one: the schemes differ most at the low end (measured costs: README
"Results"). Writes k10.{csv,png,json} to DIR (runs/k10).

The planners' K×K solve is a Gauss–Jordan loop above K = 6 (`schemes.planning`): the
unrolled 10×10 elimination did not finish compiling in 15 minutes on 2 cores.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import figures, setup, sweeps

NAME = "k10"
B_MAX = tuple(k * 1e3 for k in (10, 20, 30, 50, 75, 100, 150, 200))
QUICK_B_MAX = (20e3, 100e3)
SPEC = sweeps.SweepSpec(axes={"B_max": B_MAX}, quick={"B_max": QUICK_B_MAX}, system="k10")
FIGURE = figures.CostFigure(
    name=NAME,
    description="LQR cost vs bandwidth budget, K = n = 10",
    spec=SPEC,
    **figures.B_MAX_AXIS,
)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu()
    return figures.run_cost_figure(FIGURE, argv)


if __name__ == "__main__":
    main()
