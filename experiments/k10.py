"""Figure: average LQR cost per cycle vs B_max with K = n = 10 sensors (paper Fig. "K=10").

    python -m experiments.k10 [--quick] [--out DIR] [--seed 0] [--episodes 300]

System `k10` (K = n = m = 10, Φ with N(0, 1) entries scaled to spectral radius 1.1,
Γ = C = V = I; see sc3jax.loop.scenario.paper_scenario), B_max ∈ {10, 20, 30, 50, 75,
100, 150, 200} kHz (--quick: {20, 100}); the schemes of cost_vs_bmax, planners included,
log y. The range reaches down to 10 kHz because this system (spectral radius 1.1, V = I)
is easier than the four-sensor one: the schemes differ most at the low end (measured
costs: README "Results"). Writes k10.{csv,png,json} and k10_gap.png to DIR (runs/k10).

300 evaluation episodes per point instead of the other figures' 1000 (`K10_EPISODES`;
`--episodes` changes it): at K = 10 the planners cost about 25 ms (mpc) and 3 ms
(greedy) per env-cycle on one CPU core (experiments/bench_scale.py; greedy's n×n
objective, mpc's greedy continued along 8 sampled cycles) and the bound more; a chunk of
4 points took about 75 CPU-minutes with 300 episodes (compilation included), so 1000
episodes would take about 4 h on 2 cores.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import figures, setup, sweeps

NAME = "k10"
B_MAX = tuple(k * 1e3 for k in (10, 20, 30, 50, 75, 100, 150, 200))
QUICK_B_MAX = (20e3, 100e3)
K10_EPISODES = 300
SPEC = sweeps.SweepSpec(axes={"B_max": B_MAX}, quick={"B_max": QUICK_B_MAX}, system="k10",
                        episodes=K10_EPISODES)  # fmt: skip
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
