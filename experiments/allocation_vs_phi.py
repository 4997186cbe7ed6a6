"""Figure: DRL bandwidth share of sensor 1 vs Φ_11 in the decoupled system (paper Fig.
"allocation vs state transition parameter", §IV-D).

    python -m experiments.allocation_vs_phi [--quick] [--out DIR] [--seed 0]

Decoupled system (`system="decoupled"`: Φ = diag(Φ_11, 1.5, 1.5, 1.5), Γ = V = I),
Φ_11 ∈ {0.5, 0.8, 1.0, 1.2, 1.5, 1.8, 2.0} (axis `Phi00`; the LQR gain is re-derived
for each), B_max = 100 kHz, drl only (3 seeds per point); the share is the mean of
B_1/B_max over 1000 evaluation episodes, error bars the 95% Student-t CI over seeds.
--quick: Φ_11 ∈ {0.8, 1.5}. Writes allocation_vs_phi.{csv,png,json} to DIR.

B_max = 100 kHz, not the paper's 50 kHz (model §5): at 50 kHz this system diverges
under equal allocation at every Φ_11 and under greedy for large Φ_11 — three
subsystems at 1.5 with V = I already need about all the information 50 kHz carries at
an equal split (log2 1.5 bit per cycle each, the least a scalar loop at 1.5 needs). At
100 kHz greedy is stable over the whole range and its share of sensor 1 rises with
Φ_11, the paper's trend. Measured shares: README "Results".
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import figures, setup, sweeps

NAME = "allocation_vs_phi"
B_MAX = 100e3
PHI11 = (0.5, 0.8, 1.0, 1.2, 1.5, 1.8, 2.0)
SPEC = sweeps.SweepSpec(
    axes={"Phi00": PHI11},
    quick={"Phi00": (0.8, 1.5)},
    system="decoupled",
    overrides={"B_max": B_MAX},
    schemes=("drl",),
)
FIGURE = figures.ShareFigure(
    name=NAME,
    description="DRL bandwidth allocation vs Φ11, decoupled system (B_max 100 kHz)",
    spec=SPEC,
    x="Phi00",
    xlabel="state transition parameter of subsystem 1, $\\Phi_{11}$",
    table_label="Phi_11",
    reference_x=1.0,
    reference_label="$\\Phi_{11} = 1$ (open-loop stability limit)",
)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu()
    return figures.run_share_figure(FIGURE, argv)


if __name__ == "__main__":
    main()
