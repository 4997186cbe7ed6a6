"""The sweep-driven figures: a figure is a dataclass (what to sweep, what to draw) and a
runner that parses the arguments, runs the sweep, draws, prints the table and writes
``<name>.{csv,png,json}`` into its output directory (default runs/<name>).

- `CostFigure`: mean LQR cost per cycle of every scheme vs one axis (cost_vs_*, k10);
- `DerivedFigure`: other metrics of a cost figure's sweep, read from its chunks when its
  output directory is beside (state_input_cost, throughput);
- `ShareFigure`: DRL bandwidth share of sensor 1 vs one axis (allocation_vs_*).

The JSON holds the PPO config, the grid, the budgets, wall times, the machine load and
the base scenario (`Scenario.to_dict()`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from experiments import plotting, setup, sweeps, tables


def khz(hz: float) -> float:
    return hz / 1e3


#: The B_max axis of a cost figure, shown in kHz.
B_MAX_AXIS: dict[str, Any] = {"x": "B_max", "xlabel": "bandwidth budget $B_{max}$ (kHz)",
                              "x_transform": khz, "table_label": "B_max kHz"}  # fmt: skip


def budget_note(b: dict[str, Any]) -> str:
    """'<episodes> episodes, DRL: <seeds> seed(s) × <steps> steps' of budget `b`."""
    return f"{b['episodes']} episodes, DRL: {b['seeds']} seed(s) × {b['total_steps']:,} steps"


def _finish(
    args: Any,
    clock: setup.RunClock,
    out: Path,
    name: str,
    result: sweeps.SweepResult,
    spec: sweeps.SweepSpec,
) -> dict[str, Any]:
    """Write CSV and JSON (sweep config, run info, base scenario); the run's config."""
    config = {**sweeps.sweep_config(result, spec),
              **clock.info(args.quick, sweeps.figure_budget(args, spec))}  # fmt: skip
    sweeps.write_outputs(setup.output_paths(out, name), name, result.rows, config,
                         spec.base_scenario())  # fmt: skip
    return config


@dataclasses.dataclass(frozen=True)
class CostFigure:
    """A cost-vs-parameter figure: mean LQR cost per cycle of every scheme vs `x`."""

    name: str
    description: str
    spec: sweeps.SweepSpec
    x: str
    xlabel: str
    x_transform: Callable[[float], float] = float
    logx: bool = False
    logy: bool = True
    title: str = ""
    table_label: str = ""  # the x column's header in the printed table (default: x)


def run_cost_figure(fig: CostFigure, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Parse `argv`, run the sweep, write CSV / PNG / JSON, print the table."""
    clock = setup.RunClock()
    args = setup.parse_args(fig.description, argv, add=sweeps.add_spec_args)
    out = setup.out_dir(args, fig.name)
    spec = sweeps.spec_from_args(fig.spec, args, fig.x)
    result = sweeps.figure_sweep(args, out, spec)
    shown = [r for r in result.rows if r["scheme"] in spec.schemes]
    paths = setup.output_paths(out, fig.name)
    b = sweeps.figure_budget(args, spec)
    title = fig.title or f"{fig.description}\n({budget_note(b)})"
    plotting.plot_lines(shown, fig.x, "cost_mean", paths["png"], xlabel=fig.xlabel,
                        ylabel="average LQR cost per cycle", title=title,
                        x_transform=fig.x_transform, logy=fig.logy, logx=fig.logx)  # fmt: skip
    print(f"{fig.description}: mean LQR cost per cycle ± 95% CI over {b['episodes']} episodes")
    print(tables.cost_table(shown, fig.x, spec.schemes, x_label=fig.table_label or fig.x,
                            x_transform=fig.x_transform))  # fmt: skip
    if "prescient" in spec.schemes:
        paths["gap_png"] = out / f"{fig.name}_gap.png"
        plotting.plot_gap(shown, fig.x, paths["gap_png"], xlabel=fig.xlabel,
                          title=f"gap to the prescient bound\n({budget_note(b)})",
                          x_transform=fig.x_transform, logx=fig.logx)  # fmt: skip
        print(tables.gap_table(shown, fig.x, spec.schemes, x_label=fig.table_label or fig.x,
                               x_transform=fig.x_transform))  # fmt: skip
    config = _finish(args, clock, out, fig.name, result, spec)
    print(f"wrote {out}/{fig.name}.{{csv,png,json}} in {config['wall_seconds']:.1f} s "
          f"(sweep {result.seconds:.1f} s)")  # fmt: skip
    return {"rows": result.rows, **paths}


@dataclasses.dataclass(frozen=True)
class DerivedFigure:
    """Other `metrics` of `source`'s sweep; `draw(rows, png_path, budget)` draws them."""

    name: str
    description: str
    source: CostFigure
    metrics: tuple[str, ...]
    draw: Callable[[list[dict], Path, dict[str, Any]], None]


def run_derived_figure(fig: DerivedFigure, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run or resume the source's sweep — reading the source figure's chunks when its
    directory is beside the output — then draw, print the metrics table and write
    name.{csv,json}."""
    clock = setup.RunClock()
    args = setup.parse_args(fig.description, argv)
    out = setup.out_dir(args, fig.name)
    src = fig.source
    result = sweeps.figure_sweep(args, out, src.spec, reuse_from=src.name)
    shown = [r for r in result.rows if r["scheme"] in src.spec.schemes]
    paths = setup.output_paths(out, fig.name)
    b = sweeps.figure_budget(args, src.spec)
    fig.draw(shown, paths["png"], b)
    reused = f" (reused {result.sweep_dir})" if result.reused else ""
    print(f"{fig.description}: mean per cycle over {b['episodes']} episodes{reused}")
    print(tables.metric_table(shown, src.x, src.spec.schemes, fig.metrics,
                              x_label=src.table_label or src.x,
                              x_transform=src.x_transform))  # fmt: skip
    config = _finish(args, clock, out, fig.name, result, src.spec)
    print(f"wrote {out}/{fig.name}.{{csv,png,json}} in {config['wall_seconds']:.1f} s")
    return {"rows": result.rows, **paths}


@dataclasses.dataclass(frozen=True)
class ShareFigure:
    """DRL bandwidth share of sensor 1 (share_0) vs `x`, one line per `group` value."""

    name: str
    description: str
    spec: sweeps.SweepSpec
    x: str
    xlabel: str
    group: str = "scheme"
    labels: dict[str, str] = dataclasses.field(default_factory=dict)
    logx: bool = False
    table_label: str = ""
    reference_x: float | None = None  # a vertical marker (the default value of x)
    reference_label: str = ""


def run_share_figure(fig: ShareFigure, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Parse `argv`, run the (drl-only) sweep, write CSV / PNG / JSON, print the table."""
    clock = setup.RunClock()
    args = setup.parse_args(fig.description, argv)
    out = setup.out_dir(args, fig.name)
    spec = fig.spec
    result = sweeps.figure_sweep(args, out, spec)
    rows = result.rows
    tables.add_seed_ci(rows, list(result.grid.axes), "share_0")
    shown = [r for r in rows if r["scheme"] == "drl"]
    paths = setup.output_paths(out, fig.name)
    b = sweeps.figure_budget(args, spec)
    reference = None if fig.reference_x is None else (fig.reference_x, fig.reference_label)
    plotting.plot_shares(
        shown, paths["png"], x=fig.x, group=fig.group, labels=fig.labels,
        num_sensors=spec.base_scenario().num_sensors, xlabel=fig.xlabel,
        title=f"{fig.description}\n({b['episodes']} episodes; mean ± 95% CI over "
        f"{b['seeds']} seed(s) × {b['total_steps']:,} steps)",
        logx=fig.logx, reference=reference,
    )  # fmt: skip
    print(f"{fig.description}: DRL share of sensor 1 ± 95% CI over seeds "
          f"[cost ± CI over {b['episodes']} episodes]")  # fmt: skip
    print(tables.share_table(shown, fig.x, fig.group, fig.labels,
                             x_label=fig.table_label or fig.x))  # fmt: skip
    config = _finish(args, clock, out, fig.name, result, spec)
    print(f"wrote {out}/{fig.name}.{{csv,png,json}} in {config['wall_seconds']:.1f} s")
    return {"rows": rows, **paths}
