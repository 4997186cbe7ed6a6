"""Command line: `sc3jax evaluate ...` (and `sc3jax train ...`).

Run `sc3jax <command> --help` for the options.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

#: The non-learning schemes the evaluate command runs by default (SPEC §3).
BASELINES = ("equal", "sensing", "communication", "greedy", "full")


def _scenario(args: argparse.Namespace):
    from sc3jax.scenario import Scenario, paper_scenario

    overrides: dict[str, Any] = {}
    if args.b_max is not None:
        overrides["B_max"] = args.b_max
    if args.scenario:
        scenario = Scenario.from_json(args.scenario)
        if overrides:
            data = {**scenario.to_dict(), **overrides}
            scenario = Scenario.from_dict(data)
        return scenario
    return paper_scenario(scenario_seed=args.scenario_seed, system=args.system, **overrides)


def _write_json(path: str, config: dict, scenario, results: list) -> None:
    payload = {
        "config": config,
        "scenario": scenario.to_dict(),
        "results": {r.scheme: r.to_dict() for r in results},
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(payload, indent=1))


def cmd_evaluate(args: argparse.Namespace) -> int:
    import jax

    from sc3jax.allocation import get_scheme
    from sc3jax.evaluate import evaluate, format_table

    for name in args.schemes:  # fail on unknown names before anything compiles
        get_scheme(name)
    scenario = _scenario(args)
    key = jax.random.PRNGKey(args.seed)
    results, start = [], time.perf_counter()
    for name in args.schemes:
        results.append(evaluate(scenario, name, key, episodes=args.episodes))
    elapsed = time.perf_counter() - start
    title = (
        f"B_max = {float(scenario.B_max) / 1e3:g} kHz, {args.episodes} episodes x "
        f"{scenario.horizon} cycles, seed {args.seed}: mean LQR cost per cycle"
    )
    print(format_table(results, title))
    print(f"evaluated {len(results)} schemes in {elapsed:.1f} s")
    if args.out:
        config = {
            "command": "evaluate",
            "schemes": list(args.schemes),
            "episodes": args.episodes,
            "seed": args.seed,
            "scenario_file": args.scenario,
            "system": args.system,
            "scenario_seed": args.scenario_seed,
        }
        _write_json(args.out, config, scenario, results)
        print(f"wrote {args.out}")
    return 0


def _write_metrics_csv(path: Path, metrics: dict) -> None:
    import csv

    import numpy as np

    names = sorted(metrics)
    arrays = {k: np.asarray(v) for k, v in metrics.items()}
    seeds, updates = arrays[names[0]].shape
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["seed", "update", *names])
        for i in range(seeds):
            for u in range(updates):
                writer.writerow([i, u + 1, *(float(arrays[k][i, u]) for k in names)])


def _plot_learning_curve(path: Path, metrics: dict, baselines: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    steps = np.asarray(metrics["env_steps"])
    cost = np.asarray(metrics["cost"])
    fig, ax = plt.subplots(figsize=(6, 4))
    for i in range(cost.shape[0]):
        ax.plot(steps[i], cost[i], lw=1.2, label=f"PPO seed {i} (training rollouts)")
    for r in baselines:
        ax.axhline(r.cost_mean, ls="--", lw=0.9, color="gray")
        ax.text(steps.max(), r.cost_mean, f" {r.scheme}", va="center", fontsize=7)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean LQR cost per cycle")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def cmd_train(args: argparse.Namespace) -> int:
    import dataclasses

    import jax

    from sc3jax import checkpoint, ppo
    from sc3jax.allocation import get_scheme
    from sc3jax.evaluate import evaluate, evaluate_agent, format_table, pooled

    for name in args.baselines:
        get_scheme(name)
    if args.seeds < 1:
        raise ValueError(f"seeds: must be >= 1, got {args.seeds}")
    preset = ppo.PRESETS[args.preset]
    config = ppo.PPOConfig(**{**preset, **{k: v for k, v in {
        "total_steps": args.total_steps, "num_envs": args.num_envs, "num_steps": args.num_steps,
        "minibatch_size": args.minibatch_size, "reward": args.reward,
        "reward_scale": args.reward_scale, "normalize_obs": args.normalize_obs,
        "network": args.network, "progress_every": 0 if args.quiet else 1,
    }.items() if v is not None}})  # fmt: skip
    scenario = _scenario(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    keys = jax.random.split(jax.random.key(args.seed), args.seeds)
    start = time.perf_counter()
    states, metrics = ppo.train_many(keys, scenario, config)
    jax.block_until_ready(states)
    train_seconds = time.perf_counter() - start
    print(f"trained {args.seeds} agent(s), {config.total_steps} steps each, in "
          f"{train_seconds:.1f} s (compile included)")  # fmt: skip
    checkpoint.save(out / "checkpoint", states, config, scenario)
    metrics = jax.device_get(metrics)
    _write_metrics_csv(out / "metrics.csv", metrics)

    eval_key = jax.random.PRNGKey(args.eval_seed)
    agents = [
        evaluate_agent(scenario, checkpoint.seed_state(states, i), config, eval_key,
                       episodes=args.episodes, name=f"drl_seed{i}")
        for i in range(args.seeds)
    ]  # fmt: skip
    baselines = [evaluate(scenario, n, eval_key, episodes=args.episodes) for n in args.baselines]
    results = [pooled("drl", agents), *agents, *baselines]
    _plot_learning_curve(out / "learning_curve.png", metrics, baselines)
    title = (f"B_max = {float(scenario.B_max) / 1e3:g} kHz, {args.episodes} evaluation episodes"
             f" x {scenario.horizon} cycles (eval seed {args.eval_seed})")  # fmt: skip
    print(format_table(results, title))
    run_config = {"command": "train", "ppo": dataclasses.asdict(config), "preset": args.preset,
                  "seeds": args.seeds, "seed": args.seed, "eval_seed": args.eval_seed,
                  "episodes": args.episodes, "train_seconds": train_seconds,
                  "scenario_file": args.scenario, "system": args.system,
                  "scenario_seed": args.scenario_seed}  # fmt: skip
    _write_json(str(out / "evaluation.json"), run_config, scenario, results)
    print(f"wrote {out}/: checkpoint/, metrics.csv, learning_curve.png, evaluation.json")
    return 0


def _parse_axis(text: str) -> tuple[str, tuple]:
    """'B_max=20e3,50e3' -> ('B_max', (20000.0, 50000.0)); non-numbers stay strings."""
    name, sep, values = text.partition("=")
    if not sep or not values:
        raise ValueError(f"grid: expected NAME=V1,V2,..., got {text!r}")

    def value(v: str) -> Any:
        try:
            return float(v)
        except ValueError:
            return v.strip()

    return name.strip(), tuple(value(v) for v in values.split(","))


def _load_grid_file(path: str) -> dict[str, Any]:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ValueError(f"grid file {path}: {err}") from err
    if not isinstance(data.get("axes"), dict):
        raise ValueError(f"grid file {path}: needs an [axes] table, e.g. B_max = [20e3, 50e3]")
    return data


def cmd_sweep(args: argparse.Namespace) -> int:
    import dataclasses

    from sc3jax import ppo, sweep

    spec: dict[str, Any] = _load_grid_file(args.grid_file) if args.grid_file else {"axes": {}}
    axes = {k: tuple(v if isinstance(v, list) else [v]) for k, v in spec["axes"].items()}
    axes.update(dict(_parse_axis(a) for a in args.grid))
    if not axes:
        raise ValueError("grid: give at least one axis (--grid NAME=V1,V2 or --grid-file)")
    for name in ("scenario_seed",):
        if name in axes:
            axes[name] = tuple(int(v) for v in axes[name])
    overrides = {"B_max": args.b_max} if args.b_max is not None else {}
    grid = sweep.Grid(axes=axes, system=spec.get("system", args.system),
                      scenario_seed=int(spec.get("scenario_seed", args.scenario_seed)),
                      overrides={**spec.get("overrides", {}), **overrides},
                      base_file=args.scenario)  # fmt: skip
    schemes = list(spec.get("schemes", args.schemes))
    config = ppo.PPOConfig(**ppo.PRESETS[args.preset], total_steps=args.total_steps)
    drl = sweep.drl_runner(config, seeds=args.seeds, episodes=args.episodes,
                           train_seed=args.seed) if "drl" in schemes else None  # fmt: skip
    start = time.perf_counter()
    rows = sweep.run_sweep(grid, schemes, args.out, seed=args.seed, episodes=args.episodes,
                           chunk_size=args.chunk_size, drl=drl)  # fmt: skip
    elapsed = time.perf_counter() - start
    out = Path(args.out)
    sweep.write_csv(rows, out / "results.csv")
    payload = {"config": {"command": "sweep", "grid": grid.to_dict(), "schemes": schemes,
                          "episodes": args.episodes, "seed": args.seed, "seconds": elapsed,
                          "chunk_size": args.chunk_size,
                          "ppo": dataclasses.asdict(config) if drl else None,
                          "seeds": args.seeds if drl else None},
               "scenario": grid.scenario(grid.points()[0]).to_dict()}  # fmt: skip
    (out / "sweep.json").write_text(json.dumps(payload, indent=1))
    print(f"{len(rows)} rows in {elapsed:.1f} s -> {out / 'results.csv'}")
    return 0


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    from sc3jax.scenario import SYSTEMS

    p.add_argument("--scenario", metavar="FILE", help="scenario JSON (default: paper default)")
    p.add_argument("--b-max", type=float, metavar="HZ", help="override the bandwidth budget")
    p.add_argument(
        "--system",
        default="paper",
        choices=SYSTEMS,
        help="built-in system when no --scenario is given",
    )
    p.add_argument(
        "--scenario-seed",
        type=int,
        default=0,
        help="seed of the sensor positions and P1 of the built-in scenario",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sc3jax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    ev = sub.add_parser("evaluate", help="evaluate allocation schemes on common random draws")
    _add_scenario_args(ev)
    ev.add_argument("--schemes", nargs="+", default=list(BASELINES), metavar="NAME")
    ev.add_argument("--episodes", type=int, default=1000)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--out", metavar="FILE.json", help="write results with config and scenario")
    ev.set_defaults(func=cmd_evaluate)

    tr = sub.add_parser("train", help="train PPO agents, then evaluate them next to the baselines")
    _add_scenario_args(tr)
    tr.add_argument("--preset", default="paper", choices=("paper", "tuned"),
                    help="paper: SPEC §4 exactly; tuned: + expected reward, reward scale 0.1, "
                         "observation normalisation")  # fmt: skip
    tr.add_argument("--total-steps", type=int, help="env steps per agent (default 4e5)")
    tr.add_argument("--num-envs", type=int, help="parallel environments (default 1)")
    tr.add_argument("--num-steps", type=int, help="steps per env per update (default 2048)")
    tr.add_argument("--minibatch-size", type=int, help="default 256")
    tr.add_argument("--seeds", type=int, default=1, help="agents trained at once (vmapped)")
    tr.add_argument("--seed", type=int, default=0, help="training seed")
    tr.add_argument("--reward", choices=("sampled", "expected"), help="training signal")
    tr.add_argument("--reward-scale", type=float)
    tr.add_argument("--normalize-obs", action=argparse.BooleanOptionalAction, default=None)
    tr.add_argument("--network", choices=("three_path", "mlp"))
    tr.add_argument("--episodes", type=int, default=1000, help="evaluation episodes")
    tr.add_argument("--eval-seed", type=int, default=0)
    tr.add_argument("--baselines", nargs="+", default=list(BASELINES), metavar="NAME")
    tr.add_argument("--quiet", action="store_true", help="no progress lines")
    tr.add_argument("--out", default="runs/train", metavar="DIR")
    tr.set_defaults(func=cmd_train)

    sw = sub.add_parser("sweep", help="evaluate (and train) schemes over a scenario grid")
    _add_scenario_args(sw)
    sw.add_argument("--grid", action="append", default=[], metavar="NAME=V1,V2",
                    help="a grid axis (repeatable); names: " + ", ".join(
                        ["B_max", "T", "p", "p_dbw", "sigma_w2", "rho", "g0", "Phi00",
                         "system", "scenario_seed"]))  # fmt: skip
    sw.add_argument(
        "--grid-file",
        metavar="FILE.toml",
        help="TOML with an [axes] table (and optional schemes, system, overrides)",
    )
    sw.add_argument("--schemes", nargs="+", default=list(BASELINES), metavar="NAME",
                    help="registered schemes and/or drl")  # fmt: skip
    sw.add_argument("--episodes", type=int, default=1000)
    sw.add_argument("--seed", type=int, default=0)
    sw.add_argument("--chunk-size", type=int, default=8, help="grid points per compiled chunk")
    sw.add_argument("--seeds", type=int, default=3, help="drl: agents per grid point")
    sw.add_argument("--total-steps", type=int, default=400_000, help="drl: steps per agent")
    sw.add_argument("--preset", default="tuned", choices=("paper", "tuned"))
    sw.add_argument("--out", default="runs/sweep", metavar="DIR")
    sw.set_defaults(func=cmd_sweep)
    return parser


def main(argv: list[str] | None = None) -> int:
    # Before JAX starts (it is imported lazily): single-threaded Eigen is several times
    # faster for the loop's tiny batched matrix products on CPU; a user's flag wins.
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as err:  # bad input: a clear message, no traceback
        print(f"sc3jax: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
