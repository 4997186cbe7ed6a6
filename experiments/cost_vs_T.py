# noqa: N999 (the figure keeps the paper's symbol T in its name)
"""Figure: average LQR cost per cycle vs the transmission time T (paper Fig. "LQR vs T").

    python -m experiments.cost_vs_T [--quick] [--out DIR] [--seed 0]

T ∈ {0.5, 0.6, 0.75, 1, 1.25, 1.5, 2} ms (the CSV column `T` is in seconds; --quick:
{0.75, 1.5}) at B_max = 50 kHz; schemes as cost_vs_bmax. The short end is where the
baselines diverge often and where communication-based allocation beats sensing-based
(measured costs and diverged shares: README "Results").
Writes cost_vs_T.{csv,png,json} to DIR (runs/cost_vs_T).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import figures, setup, sweeps

NAME = "cost_vs_T"
T_MS = (0.5, 0.6, 0.75, 1.0, 1.25, 1.5, 2.0)
QUICK_T_MS = (0.75, 1.5)
SPEC = sweeps.SweepSpec(
    axes={"T": tuple(t * 1e-3 for t in T_MS)}, quick={"T": tuple(t * 1e-3 for t in QUICK_T_MS)}
)


def ms(seconds: float) -> float:
    return seconds * 1e3


FIGURE = figures.CostFigure(
    name=NAME,
    description="LQR cost vs transmission time (B_max 50 kHz)",
    spec=SPEC,
    x="T",
    xlabel="transmission time $T$ (ms)",
    x_transform=ms,
    table_label="T ms",
)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu()
    return figures.run_cost_figure(FIGURE, argv)


if __name__ == "__main__":
    main()
