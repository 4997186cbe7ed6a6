"""Shared plumbing of the figure scripts (SPEC §5): arguments, budgets, sweeps, outputs.

Every figure script is runnable as ``python -m experiments.<name> [--quick] [--out DIR]``
and importable (``main(argv)``). A script writes into its output directory (default
``runs/<name>``):

- ``<name>.csv``: every evaluated point as written by `sc3jax.sweep.write_csv` (grid axes,
  scheme, seeds, cost_mean, cost_ci95, state_cost, input_cost, throughput, diverged,
  nonfinite, expected_cost, share_0..K-1); the `drl` rows pool the seeds (per-episode
  costs averaged over the seeds on the same draws, CI over episodes), `drl_seed<i>` rows
  are the single agents;
- ``<name>.png``: the figure (units on the axes, one line per scheme, 95% CI error bars);
- ``<name>.json``: the PPO config, the grid, the budgets, wall times, the machine load, and
  the base scenario (`Scenario.to_dict()`);
- ``sweep/<settings hash>/chunks/``: the sweep's finished chunks (a rerun with the same
  settings resumes from them). The hash covers the grid, schemes, budgets and DRL
  settings, so runs with other settings (quick vs full, another PPO config) keep their
  chunks side by side instead of recomputing each other's (`run_sweep` recomputes a
  chunk whose fingerprint does not match, in place).

Budgets (`budget`): full mode is the paper's (3 seeds × 4e5 steps, 1000 evaluation
episodes); ``--quick`` is a smoke run whose static shapes (PPO config, episodes, chunk
size) are the same for every script, so that in one Python process the compiled
programs are reused from script to script (tests/test_experiments.py).

CPU: unless ``XLA_FLAGS`` is already set, importing this module sets single-threaded
Eigen (several times faster for the loop's tiny matrix products) and one XLA host device
per available core (at most 8): `run_sweep` shards each chunk's points over the devices,
which is what puts every core to work (one vmapped program runs on one core).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any


def _default_xla_flags() -> str:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    devices = max(1, min(cores, 8))
    return f"--xla_cpu_multi_thread_eigen=false --xla_force_host_platform_device_count={devices}"


# Before JAX starts its CPU backend; a user's (or the test suite's) XLA_FLAGS win.
os.environ.setdefault("XLA_FLAGS", _default_xla_flags())

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

#: Schemes of every cost figure (SPEC §5).
COST_SCHEMES = ("drl", "equal", "sensing", "communication", "greedy", "full")
LABELS = {
    "drl": "DRL (PPO)",
    "equal": "Equal",
    "sensing": "Sensing-based",
    "communication": "Communication-based",
    "greedy": "Greedy (myopic)",
    "full": "Full bandwidth (reference)",
    "scheduling": "DRL scheduling",
}
MARKERS = dict(zip(LABELS, "os^vDx*", strict=True))
#: Metric columns that must be numbers (never NaN) in every CSV row.
METRICS = ("cost_mean", "cost_ci95", "state_cost", "input_cost", "throughput", "diverged")


# --------------------------------------------------------------------------- arguments, budgets


def parse_args(
    description: str,
    argv: Sequence[str] | None = None,
    add: Callable[[argparse.ArgumentParser], None] | None = None,
) -> argparse.Namespace:
    """The common options (`--quick`, `--out`, `--seed`, `--chunk-size`, `--quiet`), plus
    any that `add(parser)` adds; `argv=None` reads sys.argv."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="tiny budgets (CI smoke run)")
    p.add_argument("--out", default=None, help="output directory (default runs/<figure>)")
    p.add_argument("--seed", type=int, default=0, help="evaluation and training seed")
    p.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help="grid points per compiled program (default: budget's; rounded up to a "
        "multiple of the device count); each trains points x seeds agents at once",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    if add is not None:
        add(p)
    return p.parse_args(None if argv is None else list(argv))


def budget(quick: bool) -> dict[str, Any]:
    """Training and evaluation budgets: the paper's in full mode, tiny with --quick.

    Quick mode is identical for every script (same compiled shapes, see module doc).
    `chunk_size` 4 in full mode trains 4 points x 3 seeds = 12 agents per program, i.e.
    6 per core on 2 cores: about the cheapest per agent-update on CPU (one agent alone
    costs ~1.8x as much per update; 12-21 agents in one program ~1.1-1.2x).
    """
    if quick:
        return {"total_steps": 512, "num_steps": 256, "minibatch_size": 128, "epochs": 2,
                "seeds": 1, "episodes": 16, "chunk_size": 2}  # fmt: skip
    return {"total_steps": 400_000, "num_steps": 2048, "minibatch_size": 256, "epochs": 10,
            "seeds": 3, "episodes": 1000, "chunk_size": 4}  # fmt: skip


def ppo_config(quick: bool):
    """PPOConfig: preset "tuned" (expected-cost reward, reward scale 0.1, observation
    normalisation) on the paper's hyperparameters, with the budget's steps and batches."""
    from sc3jax import ppo

    b = budget(quick)
    fields = {k: b[k] for k in ("total_steps", "num_steps", "minibatch_size", "epochs")}
    return ppo.PPOConfig(**ppo.PRESETS["tuned"], **fields)


def out_dir(args: argparse.Namespace, name: str) -> Path:
    path = Path(args.out or Path("runs") / name)
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_json(path: Path, payload: dict) -> None:
    path.write_text(json.dumps(payload, indent=1, default=float))


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


# --------------------------------------------------------------------------- statistics

#: Two-sided 95% Student-t quantiles t_{0.975, df}, df = 1..30 (CI over a few seeds).
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip


def t_ci95(values: Sequence[float]) -> float:
    """Half-width of the 95% Student-t CI of the mean of `values` (finite ones); 0 for a
    single value (no spread to estimate)."""
    xs = [float(v) for v in values if math.isfinite(float(v))]
    n = len(xs)
    if n < 2:
        return 0.0
    mean = sum(xs) / n
    sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1))
    t = _T975[n - 2] if n - 1 <= len(_T975) else 1.96
    return t * sd / math.sqrt(n)


# --------------------------------------------------------------------------- sweeps


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A figure's grid: full-mode `axes`, the `quick` subset (≤ 2 values per axis), the
    base system and scenario overrides, and the schemes."""

    axes: dict[str, tuple]
    quick: dict[str, tuple]
    system: str = "paper"
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
    schemes: tuple[str, ...] = COST_SCHEMES

    def grid(self, quick: bool):
        from sc3jax.sweep import Grid

        return Grid(axes=dict(self.quick if quick else self.axes), system=self.system,
                    overrides=dict(self.overrides))  # fmt: skip

    def base_scenario(self):
        from sc3jax.scenario import paper_scenario

        return paper_scenario(system=self.system, **self.overrides)


def add_spec_args(p: argparse.ArgumentParser) -> None:
    """`--schemes` and `--values`: explore a figure's range (e.g. baselines only)."""
    p.add_argument("--schemes", nargs="+", default=None, metavar="NAME",
                   help="schemes to run (default: the figure's)")  # fmt: skip
    p.add_argument(
        "--values",
        type=float,
        nargs="+",
        default=None,
        metavar="X",
        help="values of the x axis, in the CSV's units (default: the figure's)",
    )


def spec_from_args(spec: SweepSpec, args: argparse.Namespace, x: str) -> SweepSpec:
    """`spec` with `--schemes` / `--values` applied (the values replace the x axis in both
    the full and the quick grid)."""
    if getattr(args, "schemes", None):
        spec = dataclasses.replace(spec, schemes=tuple(args.schemes))
    if getattr(args, "values", None):
        values = tuple(args.values)
        spec = dataclasses.replace(spec, axes={**spec.axes, x: values},
                                   quick={**spec.quick, x: values})  # fmt: skip
    return spec


def _settings(args: argparse.Namespace, schemes: Sequence[str]) -> dict[str, Any]:
    b = budget(args.quick)
    chunk = args.chunk_size or b["chunk_size"]
    return {"ppo": dataclasses.asdict(ppo_config(args.quick)) if "drl" in schemes else None,
            "seeds": b["seeds"], "train_seed": args.seed, "eval_seed": args.seed,
            "episodes": b["episodes"], "chunk_size": chunk}  # fmt: skip


def _settings_hash(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]


@dataclasses.dataclass
class SweepResult:
    rows: list[dict]
    grid: Any
    settings: dict[str, Any]
    sweep_dir: Path
    seconds: float
    reused: bool  # chunks came from another figure's directory


def figure_sweep(
    args: argparse.Namespace,
    out: Path,
    spec: SweepSpec,
    reuse_from: str | None = None,
) -> SweepResult:
    """Run (or resume) the sweep of `spec` under the budget of `args`.

    The chunks go to ``out/sweep/<hash>/``; with `reuse_from` (a figure name), the same
    settings' chunk directory of that figure beside `out` (``out.parent/<reuse_from>``) is
    used when it exists, so e.g. state_input_cost reads cost_vs_bmax's finished sweep.
    """
    from sc3jax.sweep import drl_runner, run_sweep

    b = budget(args.quick)
    schemes = tuple(spec.schemes)
    grid = spec.grid(args.quick)
    settings = _settings(args, schemes)
    sub = Path("sweep") / _settings_hash({"grid": grid.to_dict(), "schemes": list(schemes),
                                          **settings})  # fmt: skip
    sweep_dir, reused = out / sub, False
    if reuse_from is not None and (out.parent / reuse_from / sub).is_dir():
        sweep_dir, reused = out.parent / reuse_from / sub, True
    drl = None
    if "drl" in schemes:
        drl = drl_runner(ppo_config(args.quick), seeds=b["seeds"], episodes=b["episodes"],
                         train_seed=args.seed)  # fmt: skip
    start = time.perf_counter()
    rows = run_sweep(grid, schemes, sweep_dir, seed=args.seed, episodes=b["episodes"],
                     chunk_size=settings["chunk_size"], progress=not args.quiet,
                     drl=drl)  # fmt: skip
    seconds = time.perf_counter() - start
    return SweepResult(rows, grid, settings, sweep_dir, seconds, reused)


def run_info(args: argparse.Namespace, started: float, load_start: list | None) -> dict:
    import jax

    return {"quick": bool(args.quick), "budget": budget(args.quick),
            "wall_seconds": time.perf_counter() - started,
            "devices": [str(d) for d in jax.devices()],
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "load_average_start": load_start, "load_average_end": load_average()}  # fmt: skip


def output_paths(out: Path, name: str) -> dict[str, Path]:
    """`<name>.csv`, `<name>.png`, `<name>.json` in `out`."""
    return {k: out / f"{name}.{k}" for k in ("csv", "png", "json")}


def write_outputs(
    paths: dict[str, Path],
    name: str,
    rows: list[dict],
    config: dict[str, Any],
    scenario: Any,
) -> None:
    """The CSV of every row, and the JSON of the config and the base scenario."""
    from sc3jax.sweep import write_csv

    write_csv(rows, paths["csv"])
    write_json(paths["json"], {"figure": name, "config": config, "scenario": scenario.to_dict()})


def sweep_config(result: SweepResult, spec: SweepSpec) -> dict[str, Any]:
    return {"grid": result.grid.to_dict(), "schemes": list(spec.schemes),
            **result.settings, "sweep_dir": str(result.sweep_dir),
            "reused_sweep": result.reused, "sweep_seconds": result.seconds}  # fmt: skip


# --------------------------------------------------------------------------- plots


def draw_lines(
    ax: Any,
    rows: Sequence[dict],
    x: str,
    y: str,
    *,
    x_transform: Callable[[float], float] = float,
    group: str = "scheme",
    err: str | None = "cost_ci95",
    linestyle: str = "-",
    label_suffix: str = "",
    labels: dict[str, str] | None = None,
    markers: dict[str, str] | None = None,
) -> None:
    """One line per `group` value (sorted by x), with error bars from column `err`."""
    labels = {**LABELS, **(labels or {})}
    markers = {**MARKERS, **(markers or {})}
    for g in dict.fromkeys(r[group] for r in rows):
        pts = sorted((r for r in rows if r[group] == g), key=lambda r: float(r[x]))
        xs = [x_transform(float(r[x])) for r in pts]
        ys = [float(r[y]) for r in pts]
        es = [float(r[err]) for r in pts] if err else None
        label = labels.get(str(g), str(g)) + label_suffix
        ax.errorbar(xs, ys, yerr=es, marker=markers.get(str(g), "o"), capsize=3, label=label,
                    linestyle=linestyle, markersize=5)  # fmt: skip


def plot_lines(
    rows: Sequence[dict],
    x: str,
    y: str,
    path: Path,
    *,
    xlabel: str,
    ylabel: str,
    title: str = "",
    x_transform: Callable[[float], float] = float,
    logy: bool = False,
    logx: bool = False,
    group: str = "scheme",
    err: str | None = "cost_ci95",
    labels: dict[str, str] | None = None,
    markers: dict[str, str] | None = None,
) -> None:
    """One line per `group` value with error bars (95% CI) — the paper's figure style."""
    fig, ax = plt.subplots(figsize=(6, 4.2))
    draw_lines(ax, rows, x, y, x_transform=x_transform, group=group, err=err, labels=labels,
               markers=markers)  # fmt: skip
    finish_axes(ax, xlabel, ylabel, title, logx=logx, logy=logy)
    save(fig, path)


def finish_axes(
    ax: Any, xlabel: str, ylabel: str, title: str = "", *, logx: bool = False, logy: bool = False
) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if logx:
        ax.set_xscale("log")
    elif isinstance(ax.xaxis.get_major_formatter(), matplotlib.ticker.ScalarFormatter):
        # env steps up to 4e5: a "1e5" offset instead of run-together tick labels
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    if logy:
        ax.set_yscale("log")
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3, which="both" if logy else "major")
    ax.legend(fontsize=8)


def save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


# --------------------------------------------------------------------------- tables


def _fmt_cost(r: dict) -> str:
    text = f"{r['cost_mean']:.4g} ± {r['cost_ci95']:.2g}"
    if r["diverged"] > 0:
        text += f" ({r['diverged']:.1%} div)"
    return text


def metric_table(
    rows: Sequence[dict],
    x: str,
    schemes: Sequence[str],
    metrics: Sequence[str],
    *,
    x_label: str,
    x_transform: Callable[[float], float] = float,
) -> str:
    """Per x value: each scheme's `metrics` (e.g. state / input cost), '/'-separated."""
    by = {(float(r[x]), r["scheme"]): r for r in rows}
    xs = sorted({float(r[x]) for r in rows})
    width = max(16, 11 * len(metrics) + 2)
    header = f"{x_label:>12}" + "".join(f"{s:>{width}}" for s in schemes)
    lines = [f"{'':>12}  each: {' / '.join(metrics)}", header, "-" * len(header)]
    for xv in xs:
        line = f"{x_transform(xv):>12.4g}"
        for s in schemes:
            r = by.get((xv, s))
            text = " / ".join(f"{r[m]:.4g}" for m in metrics) if r else "-"
            line += f"{text:>{width}}"
        lines.append(line)
    return "\n".join(lines)


def cost_table(
    rows: Sequence[dict],
    x: str,
    schemes: Sequence[str],
    *,
    x_label: str,
    x_transform: Callable[[float], float] = float,
    verdict: bool = True,
) -> str:
    """Per x value: each scheme's mean cost ± 95% CI (and diverged share); with `verdict`,
    whether drl beats sensing and communication (lower mean; '*' where the CIs do not
    overlap) and drl's relative gap to greedy and to full."""
    by = {(float(r[x]), r["scheme"]): r for r in rows}
    xs = sorted({float(r[x]) for r in rows})
    width = 32
    header = f"{x_label:>12}" + "".join(f"{s:>{width}}" for s in schemes)
    if verdict:
        header += f"{'drl<sens':>10}{'drl<comm':>10}{'vs greedy':>11}{'vs full':>10}"
    lines = [header, "-" * len(header)]
    for xv in xs:
        line = f"{x_transform(xv):>12.4g}"
        for s in schemes:
            r = by.get((xv, s))
            line += f"{' ' + _fmt_cost(r) if r else '-':>{width}}"
        drl = by.get((xv, "drl"))
        if verdict and drl:
            for other in ("sensing", "communication"):
                o = by.get((xv, other))
                if o is None:
                    line += f"{'-':>10}"
                    continue
                beats = drl["cost_mean"] < o["cost_mean"]
                sure = drl["cost_mean"] + drl["cost_ci95"] < o["cost_mean"] - o["cost_ci95"]
                line += f"{('yes' + ('*' if sure else '')) if beats else 'no':>10}"
            for other, w in (("greedy", 11), ("full", 10)):
                o = by.get((xv, other))
                gap = (drl["cost_mean"] / o["cost_mean"] - 1) if o and o["cost_mean"] else None
                line += f"{f'{gap:+.1%}' if gap is not None else '-':>{w}}"
        lines.append(line)
    return "\n".join(lines)


# --------------------------------------------------------------------------- cost figures


@dataclasses.dataclass(frozen=True)
class CostFigure:
    """A cost-vs-parameter figure: mean LQR cost per cycle of every scheme vs `x`."""

    name: str
    description: str
    spec: SweepSpec
    x: str
    xlabel: str
    x_transform: Callable[[float], float] = float
    logx: bool = False
    logy: bool = True
    title: str = ""
    table_label: str = ""  # the x column's header in the printed table (default: x)


def run_cost_figure(fig: CostFigure, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Parse `argv`, run the sweep, write CSV / PNG / JSON, print the table."""
    started, load_start = time.perf_counter(), load_average()
    args = parse_args(fig.description, argv, add=add_spec_args)
    out = out_dir(args, fig.name)
    spec = spec_from_args(fig.spec, args, fig.x)
    result = figure_sweep(args, out, spec)
    rows = result.rows
    shown = [r for r in rows if r["scheme"] in spec.schemes]
    paths = output_paths(out, fig.name)
    b = budget(args.quick)
    title = fig.title or (f"{fig.description}\n({b['episodes']} episodes, "
                          f"DRL: {b['seeds']} seed(s) × {b['total_steps']:,} steps)")  # fmt: skip
    plot_lines(shown, fig.x, "cost_mean", paths["png"], xlabel=fig.xlabel,
               ylabel="average LQR cost per cycle", title=title, x_transform=fig.x_transform,
               logy=fig.logy, logx=fig.logx)  # fmt: skip
    print(f"{fig.description}: mean LQR cost per cycle ± 95% CI over {b['episodes']} episodes")
    print(cost_table(shown, fig.x, spec.schemes, x_label=fig.table_label or fig.x,
                     x_transform=fig.x_transform))  # fmt: skip
    config = {**sweep_config(result, spec), **run_info(args, started, load_start)}
    write_outputs(paths, fig.name, rows, config, spec.base_scenario())
    print(f"wrote {out}/{fig.name}.{{csv,png,json}} in {config['wall_seconds']:.1f} s "
          f"(sweep {result.seconds:.1f} s)")  # fmt: skip
    return {"rows": rows, **paths}


class Timer:
    def __enter__(self) -> Timer:
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.seconds = time.perf_counter() - self.start


# --------------------------------------------------------------------------- allocation figures


def add_seed_ci(rows: list[dict], axes: Sequence[str], metric: str, scheme: str = "drl") -> None:
    """Add `<metric>_ci95` to each `scheme` row: the 95% Student-t CI over its seeds
    (`<scheme>_seed<i>` rows of the same grid point; 0 with one seed)."""
    per_point: dict[tuple, list[float]] = {}
    for r in rows:
        if r["scheme"].startswith(f"{scheme}_seed"):
            per_point.setdefault(tuple(r[a] for a in axes), []).append(float(r[metric]))
    for r in rows:
        if r["scheme"] == scheme:
            r[f"{metric}_ci95"] = t_ci95(per_point.get(tuple(r[a] for a in axes), []))


@dataclasses.dataclass(frozen=True)
class ShareFigure:
    """DRL bandwidth share of sensor 1 (share_0) vs `x`, one line per `group` value."""

    name: str
    description: str
    spec: SweepSpec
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
    started, load_start = time.perf_counter(), load_average()
    args = parse_args(fig.description, argv)
    out = out_dir(args, fig.name)
    spec = fig.spec
    result = figure_sweep(args, out, spec)
    rows = result.rows
    axes = list(result.grid.axes)
    add_seed_ci(rows, axes, "share_0")
    shown = [r for r in rows if r["scheme"] == "drl"]
    paths = output_paths(out, fig.name)
    b = budget(args.quick)
    K = spec.base_scenario().num_sensors
    plt_fig, ax = plt.subplots(figsize=(6, 4.2))
    draw_lines(ax, shown, fig.x, "share_0", group=fig.group, err="share_0_ci95",
               labels=fig.labels, markers=dict(zip(fig.labels, "os^vD", strict=False)))  # fmt: skip
    ax.axhline(1 / K, color="gray", ls=":", lw=1, label=f"equal share 1/K = {1 / K:g}")
    if fig.reference_x is not None:
        ax.axvline(fig.reference_x, color="gray", ls="--", lw=0.8, label=fig.reference_label)
    top = max((float(r["share_0"]) + float(r["share_0_ci95"]) for r in shown), default=0.0)
    ax.set_ylim(0, min(1.0, max(0.5, 1.15 * top)))
    finish_axes(ax, fig.xlabel, "DRL bandwidth share of sensor 1, $B_1 / B_{max}$",
                f"{fig.description}\n({b['episodes']} episodes; mean ± 95% CI over "
                f"{b['seeds']} seed(s) × {b['total_steps']:,} steps)", logx=fig.logx)  # fmt: skip
    save(plt_fig, paths["png"])
    groups = list(dict.fromkeys(r[fig.group] for r in shown))
    x_label = fig.table_label or fig.x
    print(f"{fig.description}: DRL share of sensor 1 ± 95% CI over seeds "
          f"[cost ± CI over {b['episodes']} episodes]")  # fmt: skip
    header = f"{x_label:>12}" + "".join(f"{fig.labels.get(g, g)[:34]:>36}" for g in groups)
    lines = [header, "-" * len(header)]
    by = {(float(r[fig.x]), r[fig.group]): r for r in shown}
    for xv in sorted({float(r[fig.x]) for r in shown}):
        line = f"{xv:>12.4g}"
        for g in groups:
            r = by.get((xv, g))
            text = (f" {r['share_0']:.3f} ± {r['share_0_ci95']:.2g} [{_fmt_cost(r)}]"
                    if r else "-")  # fmt: skip
            line += f"{text:>36}"
        lines.append(line)
    print("\n".join(lines))
    config = {**sweep_config(result, spec), **run_info(args, started, load_start)}
    write_outputs(paths, fig.name, rows, config, spec.base_scenario())
    print(f"wrote {out}/{fig.name}.{{csv,png,json}} in {config['wall_seconds']:.1f} s")
    return {"rows": rows, **paths}
