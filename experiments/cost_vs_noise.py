"""Figure: average LQR cost per cycle vs the sensing-noise variance σ_w² (paper Fig.
"LQR vs sensor noise").

    python -m experiments.cost_vs_noise [--quick] [--out DIR] [--seed 0]

σ_w² ∈ {0.01, 0.1, 0.5, 1, 2, 5, 10}, the same for every sensor (axis `sigma_w2`; 0.1 is
the default; --quick: {0.1, 2}) at B_max = 50 kHz; schemes as cost_vs_bmax; log x.
The range is wide on purpose: at 50 kHz the quantisation noise of the coded readings
dominates, so small σ_w² barely move the cost and the baselines only separate at the
high end (measured costs: README "Results").
Writes cost_vs_noise.{csv,png,json} to DIR (runs/cost_vs_noise).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import figures, setup, sweeps

NAME = "cost_vs_noise"
SIGMA_W2 = (0.01, 0.1, 0.5, 1.0, 2.0, 5.0, 10.0)
QUICK_SIGMA_W2 = (0.1, 2.0)
SPEC = sweeps.SweepSpec(axes={"sigma_w2": SIGMA_W2}, quick={"sigma_w2": QUICK_SIGMA_W2})
FIGURE = figures.CostFigure(
    name=NAME,
    description="LQR cost vs sensing-noise variance (B_max 50 kHz)",
    spec=SPEC,
    x="sigma_w2",
    xlabel="sensing-noise variance $\\sigma_w^2$",
    logx=True,
    table_label="sigma_w2",
)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu()
    return figures.run_cost_figure(FIGURE, argv)


if __name__ == "__main__":
    main()
