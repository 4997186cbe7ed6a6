"""Figure: DRL bandwidth share of sensor 1 vs its large-scale gain g_1 for Φ1, Φ2, Φ3
(paper Fig. "allocation vs channel gain", §IV-D).

    python -m experiments.allocation_vs_gain [--quick] [--out DIR] [--seed 0]

g_1 ∈ {3.16e-14, 1e-13, ..., 3.16e-11} (half-decade steps; the default scenario's
g_1 ≈ 8.8e-14, the other sensors' gains stay at 2.2e-13, 3.2e-12, 3.4e-11) for the
systems Φ1 (paper, coupled), Φ2 = diag(1.5, 1.5, 1.5, 1.5) and Φ3 (block diagonal);
a separate agent (3 seeds) is trained for every (system, g_1), as in the paper; the
share is the mean of B_1/B_max over 1000 evaluation episodes (the same draws
everywhere), error bars the 95% Student-t CI over the seeds. --quick: Φ1, Φ2 ×
g_1 ∈ {1e-13, 1e-12}. Writes allocation_vs_gain.{csv,png,json} to DIR.

B_max = 100 kHz, not the paper's default 50 kHz (model §5): at 50 kHz the Φ2 loop
diverges under every baseline at every g_1, so an agent would learn in a regime where
every allocation fails; at 100 kHz greedy keeps all three systems stable over this g_1
range and already shows the paper's contrast (greedy's share of sensor 1 rises with g_1
for Φ1, falls for Φ2 and Φ3). g_1 = 1e-14 is left out: Φ2 diverges there even at much
larger budgets with greedy. Measured shares: README "Results".
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import figures, setup, sweeps

NAME = "allocation_vs_gain"
B_MAX = 100e3
G1 = tuple(float(f"{10 ** (e / 2):.3g}") for e in range(-27, -20))  # 3.16e-14 .. 3.16e-11
SYSTEMS = ("paper", "phi2", "phi3")
SPEC = sweeps.SweepSpec(
    axes={"system": SYSTEMS, "g0": G1},
    quick={"system": ("paper", "phi2"), "g0": (1e-13, 1e-12)},
    overrides={"B_max": B_MAX},
    schemes=("drl",),
)
FIGURE = figures.ShareFigure(
    name=NAME,
    description="DRL bandwidth allocation vs channel gain of sensor 1 (B_max 100 kHz)",
    spec=SPEC,
    x="g0",
    xlabel="large-scale channel gain of sensor 1, $g_1$",
    group="system",
    labels={
        "paper": "Φ1 (paper, coupled)",
        "phi2": "Φ2 = diag(1.5, 1.5, 1.5, 1.5)",
        "phi3": "Φ3 (block diagonal)",
    },
    logx=True,
    table_label="g_1",
    reference_x=8.8e-14,  # g_1 of the default scenario (scenario_seed 0)
    reference_label="default $g_1$",
)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu()
    return figures.run_share_figure(FIGURE, argv)


if __name__ == "__main__":
    main()
