"""The sweeps behind the figures: a figure's grid (`SweepSpec`), its run under the budget
(`figure_sweep`) and its outputs.

A sweep's chunks go to ``<out>/sweep/<settings hash>/chunks/`` (a rerun with the same
settings resumes from them). The hash covers the grid, schemes, budgets and DRL
settings, so runs with other settings (quick vs full, another PPO config) keep their
chunks side by side instead of recomputing each other's (`run_sweep` recomputes a chunk
whose fingerprint does not match, in place).

The CSV (`sc3jax.evaluation.sweep.write_csv`) has one row per point and scheme: grid
axes, scheme, seeds, cost_mean, cost_ci95, state_cost, input_cost, throughput, diverged,
nonfinite, expected_cost, share_0..K-1; the `drl` rows pool the seeds (per-episode costs
averaged over the seeds on the same draws, CI over episodes), `drl_seed<i>` rows are the
single agents.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from experiments import budgets, setup
from sc3jax import paper_scenario
from sc3jax.evaluation.sweep import Grid, drl_runner, run_sweep, write_csv

#: Schemes of every cost figure (model §5).
#: "drl" is the paper's agent (PPO, tuned), "apg" the default one (model §6.3), trained
#: beside it on the same keys (`drl_runner`'s `also`).
COST_SCHEMES = ("drl", "apg", "equal", "sensing", "communication", "greedy", "mpc",
                "prescient", "full")  # fmt: skip
#: The learned rows of a cost figure: the agents its trainer trains (`learned_rows_runner`).
LEARNED = ("drl", "apg")
#: Metric columns that must be numbers (never NaN) in every CSV row.
METRICS = ("cost_mean", "cost_ci95", "state_cost", "input_cost", "throughput", "diverged")


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A figure's grid: full-mode `axes`, the `quick` subset (≤ 2 values per axis), the
    base system and scenario overrides, and the schemes."""

    axes: dict[str, tuple]
    quick: dict[str, tuple]
    system: str = "paper"
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
    schemes: tuple[str, ...] = COST_SCHEMES
    #: Evaluation episodes per point in full mode (None: the budget's 1000).
    episodes: int | None = None

    def grid(self, quick: bool) -> Grid:
        return Grid(axes=dict(self.quick if quick else self.axes), system=self.system,
                    overrides=dict(self.overrides))  # fmt: skip

    def base_scenario(self):
        return paper_scenario(system=self.system, **self.overrides)


def _episodes(text: str) -> int:
    value = int(text)
    if not 1 <= value <= MAX_EPISODES:
        raise argparse.ArgumentTypeError(f"must be in [1, {MAX_EPISODES}], got {value}")
    return value


#: Most evaluation episodes per point that `--episodes` accepts.
MAX_EPISODES = 1_000_000


def add_spec_args(p: argparse.ArgumentParser) -> None:
    """`--schemes`, `--values`, `--episodes` and `--merge`: explore a figure's range (e.g.
    baselines only) or its evaluation budget, or complete an earlier run of it."""
    p.add_argument("--episodes", type=_episodes, default=None,
                   help="evaluation episodes per point (default: the figure's)")  # fmt: skip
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
    p.add_argument("--merge", default=None, metavar="CSV",
                   help="a CSV this figure wrote earlier (its JSON beside it) on the same grid, "
                   "episodes and seed: its rows of the schemes not run here join the figure "
                   "(e.g. --schemes apg greedy adds APG without running the planners "
                   "again; a scheme in both must agree)")  # fmt: skip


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


def figure_budget(args: argparse.Namespace, spec: SweepSpec) -> dict[str, Any]:
    """`budgets.budget` of the mode, with the evaluation episodes of `--episodes`, else
    (full mode) of the spec."""
    b = budgets.budget(args.quick)
    episodes = getattr(args, "episodes", None) or (None if args.quick else spec.episodes)
    return {**b, "episodes": episodes} if episodes else b


def settings(args: argparse.Namespace, spec: SweepSpec) -> dict[str, Any]:
    """The DRL config (key "ppo", None without drl), seeds, evaluation and chunking."""
    schemes = spec.schemes
    b = figure_budget(args, spec)
    chunk = args.chunk_size or b["chunk_size"]
    ppo = budgets.ppo_config(args.quick)
    apg = budgets.apg_config(args.quick, spec.base_scenario()) if "apg" in schemes else None
    extra = {"apg": dataclasses.asdict(apg)} if apg else {}
    return {"ppo": dataclasses.asdict(ppo) if "drl" in schemes else None, **extra,
            "seeds": b["seeds"], "train_seed": args.seed, "eval_seed": args.seed,
            "episodes": b["episodes"], "chunk_size": chunk}  # fmt: skip


def settings_hash(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]


@dataclasses.dataclass
class SweepResult:
    rows: list[dict]
    grid: Any
    settings: dict[str, Any]
    sweep_dir: Path
    seconds: float
    reused: bool  # chunks came from another figure's directory


def add_reference_cache_arg(p: argparse.ArgumentParser) -> None:
    """`--reference-cache DIR`: where `cached_references` keeps the references' results."""
    p.add_argument("--reference-cache", default=None, metavar="DIR",
                   help="the references' results (default OUT/references)")  # fmt: skip


def check_reference_cache(script: str, path: str | None) -> None:
    """A `--reference-cache` that exists but is not a directory is a usage error."""
    if path and Path(path).exists() and not Path(path).is_dir():
        setup.usage_error(script, f"--reference-cache: {path} is not a directory")


def reference_cache_dir(args: argparse.Namespace, out: Path) -> Path:
    """`--reference-cache`, else `out`/references."""
    return Path(args.reference_cache) if args.reference_cache else out / "references"


def cached_references(scenario, names: Sequence[str], eval_seed: int, episodes: int,
                      cache: Path) -> tuple[dict[str, Any], bool]:  # fmt: skip
    """The results of the schemes `names` at one point (`evaluate_many` with key
    `eval_seed`), read from the file in `cache` that an earlier run with the same settings
    wrote, else evaluated and written there; and whether they were read."""
    import jax

    from sc3jax.evaluation import EvalResult, evaluate_many
    from sc3jax.evaluation.sweep import read_chunk, scheme_settings, write_chunk

    settings = {"scenario": scenario.to_dict(), "schemes": list(names), "eval_seed": eval_seed,
                "episodes": episodes, "settings": [scheme_settings(n) for n in names]}  # fmt: skip
    fingerprint = settings_hash(settings)
    path = cache / f"{fingerprint}.json"
    saved = read_chunk(path, fingerprint)
    if saved is not None:
        return {row["scheme"]: EvalResult.from_record(row) for row in saved}, True
    results = evaluate_many(scenario, names, jax.random.key(eval_seed), episodes,
                            split_episodes=True)  # fmt: skip
    cache.mkdir(parents=True, exist_ok=True)
    write_chunk(path, fingerprint, [r.to_record() for r in results.values()])
    return results, False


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
    b = figure_budget(args, spec)
    schemes = tuple(spec.schemes)
    grid = spec.grid(args.quick)
    chosen = settings(args, spec)
    sub = Path("sweep") / settings_hash({"grid": grid.to_dict(), "schemes": list(schemes),
                                         **chosen})  # fmt: skip
    sweep_dir, reused = out / sub, False
    if reuse_from is not None and (out.parent / reuse_from / sub).is_dir():
        sweep_dir, reused = out.parent / reuse_from / sub, True
    drl = learned_rows_runner(args, spec)
    start = time.perf_counter()
    rows = run_sweep(grid, schemes, sweep_dir, seed=args.seed, episodes=b["episodes"],
                     chunk_size=chosen["chunk_size"], progress=not args.quiet,
                     drl=drl)  # fmt: skip
    seconds = time.perf_counter() - start
    return SweepResult(rows, grid, chosen, sweep_dir, seconds, reused)


def learned_rows_runner(args: argparse.Namespace, spec: SweepSpec):
    """`drl_runner` of the learned rows among the schemes ("drl": PPO, "apg"), trained in
    one program on the same keys, or None without any (e.g. `--schemes apg greedy` adds
    APG to a figure without the paper's PPO: `--merge`)."""
    b = figure_budget(args, spec)
    configs = {
        "drl": budgets.ppo_config(args.quick),
        "apg": budgets.apg_config(args.quick, spec.base_scenario()),
    }
    learned = [name for name in LEARNED if name in spec.schemes]
    if not learned:
        return None
    first, *rest = learned
    return drl_runner(configs[first], seeds=b["seeds"], episodes=b["episodes"],
                      train_seed=args.seed, name=first,
                      also={name: configs[name] for name in rest} or None)  # fmt: skip


def sweep_config(result: SweepResult, spec: SweepSpec) -> dict[str, Any]:
    """What a figure's JSON records about its sweep (the sweep directory relative to the
    output directory's parent: no path of the machine that ran it)."""
    return {"grid": result.grid.to_dict(), "schemes": list(spec.schemes),
            **result.settings, "sweep_dir": Path(*result.sweep_dir.parts[-3:]).as_posix(),
            "reused_sweep": result.reused, "sweep_seconds": result.seconds}  # fmt: skip


def write_outputs(
    paths: dict[str, Path],
    name: str,
    rows: list[dict],
    config: dict[str, Any],
    scenario: Any,
) -> None:
    """The CSV of every row, and the JSON of the config and the base scenario."""
    write_csv(rows, paths["csv"])
    setup.write_json(paths["json"], {"figure": name, "config": config,
                                     "scenario": scenario.to_dict()})  # fmt: skip
