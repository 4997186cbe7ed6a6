"""Figure: average LQR cost per cycle vs the bandwidth budget B_max (paper Fig. "LQR vs B").

    python -m experiments.cost_vs_bmax [--quick] [--out DIR] [--seed 0] [--chunk-size N]

B_max ∈ {20, 30, 40, 50, 60, 80, 100} kHz (--quick: {40, 80}); schemes drl, equal,
sensing, communication, greedy, full (`common.COST_SCHEMES`), all evaluated on the same
draws; log y axis. Full mode: 3 PPO seeds × 4e5 steps per point ("tuned" preset),
1000 evaluation episodes. Writes cost_vs_bmax.{csv,png,json} to DIR (runs/cost_vs_bmax);
state_input_cost.py and throughput.py reuse this sweep's chunks when they are beside it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from experiments import common

NAME = "cost_vs_bmax"
B_MAX = tuple(k * 1e3 for k in (20, 30, 40, 50, 60, 80, 100))
QUICK_B_MAX = (40e3, 80e3)
SPEC = common.SweepSpec(axes={"B_max": B_MAX}, quick={"B_max": QUICK_B_MAX})
FIGURE = common.CostFigure(
    name=NAME,
    description="LQR cost vs bandwidth budget",
    spec=SPEC,
    x="B_max",
    xlabel="bandwidth budget $B_{max}$ (kHz)",
    x_transform=lambda v: v / 1e3,
    table_label="B_max kHz",
)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    return common.run_cost_figure(FIGURE, argv)


def run_derived_figure(
    name: str,
    description: str,
    metrics: Sequence[str],
    draw: Callable[[list[dict], Path, dict[str, Any]], None],
    argv: Sequence[str] | None = None,
) -> dict[str, Any]:
    """A figure of other metrics of this sweep (state_input_cost, throughput): runs or
    resumes SPEC's sweep — reading this figure's chunks when its directory is beside the
    output — then `draw(rows, png_path, budget)`, prints the `metrics` table and writes
    name.{csv,json}."""
    started, load_start = time.perf_counter(), common.load_average()
    args = common.parse_args(description, argv)
    out = common.out_dir(args, name)
    result = common.figure_sweep(args, out, SPEC, reuse_from=NAME)
    shown = [r for r in result.rows if r["scheme"] in SPEC.schemes]
    paths = common.output_paths(out, name)
    b = common.budget(args.quick)
    draw(shown, paths["png"], b)
    reused = f" (reused {result.sweep_dir})" if result.reused else ""
    print(f"{description}: mean per cycle over {b['episodes']} episodes{reused}")
    print(common.metric_table(shown, "B_max", SPEC.schemes, tuple(metrics), x_label="B_max kHz",
                              x_transform=FIGURE.x_transform))  # fmt: skip
    config = {**common.sweep_config(result, SPEC), **common.run_info(args, started, load_start)}
    common.write_outputs(paths, name, result.rows, config, SPEC.base_scenario())
    print(f"wrote {out}/{name}.{{csv,png,json}} in {config['wall_seconds']:.1f} s")
    return {"rows": result.rows, **paths}


if __name__ == "__main__":
    main()
