"""Figure: average state cost x^T Q x and input cost u^T R u per cycle vs B_max (paper
Figs. "SC vs B" and "IC vs B"), two panels.

    python -m experiments.state_input_cost [--quick] [--out DIR] [--seed 0]

Same grid, schemes and budgets as cost_vs_bmax; when cost_vs_bmax's output directory
is beside DIR (e.g. runs/cost_vs_bmax next to runs/state_input_cost) and holds a sweep
with the same settings, its chunks are read instead of training again. The sweep summary
carries a 95% CI for the total cost only, so these panels have no error bars (state and
input cost are positively correlated parts of it; see cost_vs_bmax for the CI).
Writes state_input_cost.{csv,png,json} to DIR (runs/state_input_cost).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import matplotlib.pyplot as plt

from experiments import common, cost_vs_bmax

NAME = "state_input_cost"
SPEC = cost_vs_bmax.SPEC  # the same sweep (its chunks are reused)
DESCRIPTION = "State and input cost vs bandwidth budget"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    started, load_start = time.perf_counter(), common.load_average()
    args = common.parse_args(DESCRIPTION, argv)
    out = common.out_dir(args, NAME)
    spec = SPEC
    result = common.figure_sweep(args, out, spec, reuse_from=cost_vs_bmax.NAME)
    rows = result.rows
    shown = [r for r in rows if r["scheme"] in spec.schemes]
    paths = common.output_paths(out, NAME)
    b = common.budget(args.quick)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    khz = cost_vs_bmax.FIGURE.x_transform
    for ax, metric, label in (
        (axes[0], "state_cost", "average state cost $x^T Q x$ per cycle"),
        (axes[1], "input_cost", "average input cost $u^T R u$ per cycle"),
    ):
        common.draw_lines(ax, shown, "B_max", metric, x_transform=khz, err=None)
        common.finish_axes(ax, cost_vs_bmax.FIGURE.xlabel, label, logy=True)  # fmt: skip
    fig.suptitle(f"{DESCRIPTION} ({b['episodes']} episodes, DRL: {b['seeds']} seed(s) × "
                 f"{b['total_steps']:,} steps; no CI: total-cost CI in cost_vs_bmax)",
                 fontsize=10)  # fmt: skip
    common.save(fig, paths["png"])
    print(f"{DESCRIPTION}: mean per cycle over {b['episodes']} episodes"
          f"{' (reused ' + str(result.sweep_dir) + ')' if result.reused else ''}")  # fmt: skip
    print(common.metric_table(shown, "B_max", spec.schemes, ("state_cost", "input_cost"),
                              x_label="B_max kHz", x_transform=khz))  # fmt: skip
    config = {**common.sweep_config(result, spec), **common.run_info(args, started, load_start)}
    common.write_outputs(paths, NAME, rows, config, spec.base_scenario())
    print(f"wrote {out}/{NAME}.{{csv,png,json}} in {config['wall_seconds']:.1f} s")
    return {"rows": rows, **paths}


if __name__ == "__main__":
    main()
