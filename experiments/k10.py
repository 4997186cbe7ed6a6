"""Figure: average LQR cost per cycle vs B_max with K = n = 10 sensors (paper Fig. "K=10").

    python -m experiments.k10 [--quick] [--out DIR] [--seed 0]

System `k10` (K = n = m = 10, Φ with N(0, 1) entries scaled to spectral radius 1.1,
Γ = C = V = I; see sc3jax.loop.scenario.paper_scenario), B_max ∈ {10, 20, 30, 50, 75,
100, 150, 200} kHz (--quick: {20, 100}); schemes as cost_vs_bmax but without the
planners mpc and prescient (`K10_SCHEMES`), log y. The range
reaches down to 10 kHz because this system (spectral radius 1.1, V = I) is easier than
the four-sensor one: the schemes differ most at the low end (measured costs: README
"Results"). Writes k10.{csv,png,json} to DIR (runs/k10).

The planners are left out by default at K = 10 (`--schemes ... mpc prescient ...` adds
them). Their K×K solve is a Gauss–Jordan loop above K = 6 now (the unrolled 10×10
elimination did not finish compiling in 15 minutes), and the agents' training program
with the bound inside compiles in 5 min 11 s on 2 cores; but the full run with them did
not finish its first chunk of 4 points in 45 minutes on the 2 shared cores (by operation
count, greedy's 60 starts continued along every sampled path dominate mpc's work at
K = 10); sizing them for K = 10 is the scale work.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import figures, setup, sweeps

NAME = "k10"
B_MAX = tuple(k * 1e3 for k in (10, 20, 30, 50, 75, 100, 150, 200))
QUICK_B_MAX = (20e3, 100e3)
K10_SCHEMES = tuple(s for s in sweeps.COST_SCHEMES if s not in ("mpc", "prescient"))
SPEC = sweeps.SweepSpec(axes={"B_max": B_MAX}, quick={"B_max": QUICK_B_MAX}, system="k10",
                        schemes=K10_SCHEMES)  # fmt: skip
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
