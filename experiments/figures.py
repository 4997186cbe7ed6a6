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

import csv
import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from experiments import plotting, setup, sweeps, tables
from sc3jax.evaluation.sweep import in_scheme_order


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
    merged: tuple[Merged, list[dict]] | None = None,
) -> dict[str, Any]:
    """Write CSV and JSON (sweep config, run info, base scenario); the run's config. With
    `merged` (the merge and the rows it gave), those rows and what the merge added."""
    config = {**sweeps.sweep_config(result, spec),
              **clock.info(args.quick, sweeps.figure_budget(args, spec))}  # fmt: skip
    rows = result.rows
    if merged is not None:
        merge, rows = merged
        config["merged"] = merge.record(result.rows)
    sweeps.write_outputs(setup.output_paths(out, name), name, rows, config,
                         spec.base_scenario())  # fmt: skip
    return config


#: Relative agreement of a scheme's mean cost in both runs of `--merge`: the same episodes
#: give the same costs up to float rounding, which the loop amplifies near instability
#: (greedy at K = 10, 10 kHz: 3.3e-4 between jax 0.9.2 and 0.10.2); other draws differ by
#: about half the CI (≥ 1e-2 at 300 episodes).
MERGE_RTOL = 1e-3


def _usage(fig_name: str, message: str) -> None:
    setup.usage_error(fig_name, f"--merge: {message}")


@dataclasses.dataclass(frozen=True)
class Merged:
    """The rows of a cost figure written earlier (`--merge CSV`, its JSON beside), checked
    to be of the same figure, grid, episodes, evaluation seed and base scenario, so that a
    run of a few schemes (e.g. `--schemes apg greedy`) completes it without running its
    planners again; a scheme in both must agree (`check_shared`)."""

    file: str  # the CSV's name (no path of the machine)
    rows: list[dict]
    config: dict[str, Any]

    @classmethod
    def read(cls, path: Path, fig: CostFigure, spec: sweeps.SweepSpec, args: Any) -> Merged:
        """Read and check `path` before anything is computed (bad input: one line, exit 2)."""
        meta = path.with_suffix(".json")
        if path.suffix != ".csv" or not path.is_file() or not meta.is_file():
            _usage(fig.name, f"{path} is not a figure CSV with its JSON beside it")
        try:
            saved = json.loads(meta.read_text(encoding="utf-8"))
            with open(path, newline="", encoding="utf-8") as fh:
                rows = [_parsed(row) for row in csv.DictReader(fh)]
            config, scenario = saved["config"], saved["scenario"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            _usage(fig.name, f"{path}: unreadable ({type(err).__name__}: {err})")
        budget = sweeps.figure_budget(args, spec)
        checks = {"figure": (saved.get("figure"), fig.name),
                  "grid": (config.get("grid"), _json(spec.grid(args.quick).to_dict())),
                  "episodes": (config.get("episodes"), budget["episodes"]),
                  "eval_seed": (config.get("eval_seed"), args.seed)}  # fmt: skip
        for field, (theirs, ours) in checks.items():
            if theirs != ours:
                _usage(fig.name, f"{path.name} has {field} {theirs!r}, this run {ours!r}")
        if not _same_numbers(scenario, _json(spec.base_scenario().to_dict())):
            _usage(fig.name, f"{path.name} was computed on another base scenario")
        if not rows or any(fig.x not in row or "scheme" not in row for row in rows):
            _usage(fig.name, f"{path.name} has no rows with columns {fig.x!r} and 'scheme'")
        return cls(path.name, rows, config)

    def kept(self, run_rows: list[dict]) -> list[dict]:
        """The saved rows of the schemes (and seed rows) that this run did not compute."""
        computed = {row["scheme"] for row in run_rows}
        return [row for row in self.rows if row["scheme"] not in computed]

    def check_shared(self, run_rows: list[dict], fig: CostFigure) -> None:
        """Refuse (one line, exit 2) when a scheme in both runs has another mean cost at a
        point: the saved rows were not computed on this run's episodes. Learned rows are
        not compared (their training settings may differ on purpose): they replace the
        saved ones (`record` lists them)."""
        saved = {(row[fig.x], row["scheme"]): row["cost_mean"] for row in self.rows}
        for row in run_rows:
            if _learned(row["scheme"]):
                continue
            old = saved.get((row[fig.x], row["scheme"]))
            if old is not None and not math.isclose(row["cost_mean"], old, rel_tol=MERGE_RTOL):
                _usage(fig.name, f"{row['scheme']} at {fig.x} = {row[fig.x]:g} costs "
                       f"{row['cost_mean']:.6g} here, {old:.6g} in {self.file} (rtol "
                       f"{MERGE_RTOL:g}): not the same episodes; nothing merged")  # fmt: skip

    def rows_with(self, run_rows: list[dict], order: Sequence[str]) -> list[dict]:
        """This run's rows and the saved ones it lacks, ordered as a sweep orders them
        (`in_scheme_order`: the schemes of `order`, seed rows where "drl" is)."""
        return in_scheme_order(run_rows + self.kept(run_rows), order)

    def schemes_with(self, schemes: Sequence[str], order: Sequence[str]) -> tuple[str, ...]:
        """`schemes` and the saved ones, in the figure's scheme `order` (others last)."""
        names = {*schemes, *(row["scheme"] for row in self.rows)} & {*schemes, *order}
        return tuple(sorted(names, key=lambda s: order.index(s) if s in order else len(order)))

    def record(self, run_rows: list[dict]) -> dict[str, Any]:
        """What the JSON says of the merge: the file, the schemes taken from it, the learned
        rows this run replaced, its config."""
        taken = sorted({row["scheme"] for row in self.kept(run_rows)})
        saved = {row["scheme"] for row in self.rows}
        replaced = sorted({r["scheme"] for r in run_rows if _learned(r["scheme"])} & saved)
        return {"file": self.file, "schemes": taken, "replaced": replaced, "config": self.config}


def _learned(scheme: str) -> bool:
    """A trained agent's row (`drl`, `apg`, or one seed of either)."""
    return scheme.split("_seed")[0] in sweeps.LEARNED


def _parsed(row: dict[str, str]) -> dict[str, Any]:
    """A CSV row (`sweeps.write_csv`) as the sweep wrote it: numbers as numbers, empty
    fields as None."""
    text = {"scheme", "paired_vs", "verdict", "nonfinite_fields"}
    return {k: v if k in text else (None if v == "" else float(v)) for k, v in row.items()}


def _json(value: Any) -> Any:
    """`value` as its JSON round trip gives it back (lists for tuples)."""
    return json.loads(json.dumps(value))


def _same_numbers(a: Any, b: Any) -> bool:
    """Equal trees, numbers to float32 rounding (a JSON float may print either way)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_numbers(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same_numbers(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, int | float) and isinstance(b, int | float):
        return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-12)
    return a == b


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
    args = setup.parse_args(fig.description, argv, add=sweeps.add_spec_args, name=fig.name)
    out = setup.out_dir(args, fig.name)
    spec = sweeps.spec_from_args(fig.spec, args, fig.x)
    merged = Merged.read(Path(args.merge), fig, spec, args) if args.merge else None
    result = sweeps.figure_sweep(args, out, spec)
    schemes, rows = spec.schemes, result.rows
    if merged is not None:
        merged.check_shared(result.rows, fig)
        schemes = merged.schemes_with(spec.schemes, fig.spec.schemes)
        rows = merged.rows_with(result.rows, schemes)
    shown = [r for r in rows if r["scheme"] in schemes]
    paths = setup.output_paths(out, fig.name)
    b = sweeps.figure_budget(args, spec)
    title = fig.title or f"{fig.description}\n({budget_note(b)})"
    plotting.plot_lines(shown, fig.x, "cost_mean", paths["png"], xlabel=fig.xlabel,
                        ylabel="average LQR cost per cycle", title=title,
                        x_transform=fig.x_transform, logy=fig.logy, logx=fig.logx)  # fmt: skip
    print(f"{fig.description}: mean LQR cost per cycle ± 95% CI over {b['episodes']} episodes")
    print(tables.cost_table(shown, fig.x, schemes, x_label=fig.table_label or fig.x,
                            x_transform=fig.x_transform))  # fmt: skip
    if "prescient" in schemes:
        paths["gap_png"] = out / f"{fig.name}_gap.png"
        plotting.plot_gap(shown, fig.x, paths["gap_png"], xlabel=fig.xlabel,
                          title=f"gap to the prescient bound\n({budget_note(b)})",
                          x_transform=fig.x_transform, logx=fig.logx)  # fmt: skip
        print(tables.gap_table(shown, fig.x, schemes, x_label=fig.table_label or fig.x,
                               x_transform=fig.x_transform))  # fmt: skip
    config = _finish(args, clock, out, fig.name, result, spec,
                     None if merged is None else (merged, rows))  # fmt: skip
    print(f"wrote {out}/{fig.name}.{{csv,png,json}} in {config['wall_seconds']:.1f} s "
          f"(sweep {result.seconds:.1f} s)")  # fmt: skip
    return {"rows": rows, **paths}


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
    args = setup.parse_args(fig.description, argv, name=fig.name)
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
    args = setup.parse_args(fig.description, argv, name=fig.name)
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
