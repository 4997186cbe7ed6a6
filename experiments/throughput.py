"""Figure: average sum throughput Σ_k D_k (bits per control cycle) vs B_max (paper Fig.
"DR vs B").

    python -m experiments.throughput [--quick] [--out DIR] [--seed 0]

Same grid, schemes and budgets as cost_vs_bmax, and it reads that sweep's chunks when
cost_vs_bmax's output directory is beside DIR (see state_input_cost). `full` gives every
sensor all of B_max (not feasible: a reference). No error bars (the sweep summary has a CI
for the cost only). Writes throughput.{csv,png,json} to DIR (runs/throughput).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from experiments import common, cost_vs_bmax

NAME = "throughput"
SPEC = cost_vs_bmax.SPEC  # the same sweep (its chunks are reused)
DESCRIPTION = "Sum throughput vs bandwidth budget"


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
    khz = cost_vs_bmax.FIGURE.x_transform
    common.plot_lines(shown, "B_max", "throughput", paths["png"],
                      xlabel=cost_vs_bmax.FIGURE.xlabel,
                      ylabel="average sum throughput (bits per cycle)",
                      title=f"{DESCRIPTION} ({b['episodes']} episodes, DRL: {b['seeds']} "
                            f"seed(s) × {b['total_steps']:,} steps)",
                      x_transform=khz, err=None)  # fmt: skip
    print(f"{DESCRIPTION}: mean Σ_k D_k (bits per cycle) over {b['episodes']} episodes"
          f"{' (reused ' + str(result.sweep_dir) + ')' if result.reused else ''}")  # fmt: skip
    print(common.metric_table(shown, "B_max", spec.schemes, ("throughput",),
                              x_label="B_max kHz", x_transform=khz))  # fmt: skip
    config = {**common.sweep_config(result, spec), **common.run_info(args, started, load_start)}
    common.write_outputs(paths, NAME, rows, config, spec.base_scenario())
    print(f"wrote {out}/{NAME}.{{csv,png,json}} in {config['wall_seconds']:.1f} s")
    return {"rows": rows, **paths}


if __name__ == "__main__":
    main()
