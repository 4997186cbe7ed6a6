"""PPO vs APG (from scratch, and distilled from mpc) vs SAC vs TD3 at B_max = 40 kHz:
training curves, a common final evaluation.

    python -m experiments.algorithms [--quick] [--out DIR] [--seed 0] [--offpolicy-steps N]
                                     [--algorithms ppo apg apgd sac td3]

Training curves: the mean training cost per cycle (mean c_t over the env steps of each
PPO update / APG gradient step / off-policy logging cycle, exploration included; APG has
none) against env steps and against wall-clock seconds (each algorithm's measured
training time, compilation included, spread evenly over its records: one compiled program
gives no per-record times), mean ± 95% Student-t CI over seeds. The distilled APG's
fine-tuning is APG's own program at APG's budget, so when both are trained its records
are spread over its last `train_seconds["apg"]` seconds, after its distillation. The
plot averages each curve over consecutive records (at most `PLOT_POINTS` points; APG's
records, one per gradient step of 1024 env steps, are noisy); the CSV keeps every record.
Each final agent is then evaluated by the common evaluator (deterministic action,
full-horizon episodes, the same evaluation key for every agent, and for the `equal`
reference).

Budgets (`budgets.algorithm_budget`): full mode trains 3 seeds each; PPO 4e5 env steps
(the paper's); SAC and TD3 1e5 env steps: they do one gradient step (batch 256, five
networks) per env step, which makes each of their env steps far dearer than PPO's on a
CPU, and 1e5 steps is the budget at which off-policy methods are usually compared
(sample efficiency; measured wall times: README "Results"); APG (model §6.3) 4e5; the
distilled APG ("apgd") 100 DAgger steps from mpc (1024 env steps each) before its 4e5:
its curve starts after the distillation (env steps and wall-clock seconds counted from
the start, distillation included).
Quick mode: 1 seed, ~1000 env steps each, 16 evaluation episodes.

`--algorithms` trains a subset (in the order given); the files are then named after it,
e.g. algorithms_ppo_apg_apgd.* for PPO against APG and the distilled APG alone (SAC and
TD3 take most of the full run's time).

Outputs (in --out, default runs/algorithms): algorithms.csv (algorithm, seed, env_steps,
cost, expected_cost, episode_return per record; then rows with env_steps "eval" holding
the evaluation), algorithms.png, algorithms.json (configs, scenario, budgets, timings,
evaluation).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from experiments import budgets, plotting, setup, tables
from sc3jax import agents, paper_scenario
from sc3jax.evaluation import evaluate, format_table
from sc3jax.evaluation.sweep import write_csv

NAME = "algorithms"
B_MAX = 40e3
ALGORITHMS = ("ppo", "apg", "apgd", "sac", "td3")
#: Most points per plotted training curve (consecutive records averaged).
PLOT_POINTS = 100
LABELS = {"ppo": "PPO (tuned)", "apg": "APG (analytic gradients)",
          "apgd": "APG distilled from mpc, fine-tuned", "sac": "SAC", "td3": "TD3"}  # fmt: skip


def _curve_rows(
    algo: str, seeds: Sequence[int], metrics: dict, seconds: float, start: float = 0.0
) -> list[dict]:
    """One row per seed and record; the records spread evenly over (start, seconds]."""
    rows = []
    steps = np.asarray(metrics["env_steps"])
    records = steps.shape[1]
    for i, seed in enumerate(seeds):
        for j in range(records):
            rows.append({"algorithm": algo, "seed": seed, "env_steps": int(steps[i, j]),
                         "wall_seconds": start + (seconds - start) * (j + 1) / records,
                         "cost": float(metrics["cost"][i, j]),
                         "expected_cost": float(metrics["expected_cost"][i, j]),
                         "episode_return": float(metrics["episode_return"][i, j])})  # fmt: skip
    return rows


def _binned_curve(rows: list[dict], x: str) -> tuple[list[float], list[float], list[float]]:
    """x, mean cost and its 95% CI over seeds, each averaged over consecutive records
    (at most PLOT_POINTS bins; a seed's bin mean is one sample of the CI)."""
    steps = sorted({r["env_steps"] for r in rows})
    seeds = sorted({r["seed"] for r in rows})
    cost = {(r["seed"], r["env_steps"]): r["cost"] for r in rows}
    at = {(r["seed"], r["env_steps"]): r[x] for r in rows}
    width = -(-len(steps) // PLOT_POINTS)
    xs, mean, ci = [], [], []
    for first in range(0, len(steps), width):
        group = steps[first : first + width]
        per_seed = [np.nanmean([cost[s, st] for st in group]) for s in seeds]
        xs.append(float(np.mean([at[s, st] for s in seeds for st in group])))
        mean.append(float(np.nanmean(per_seed)))
        ci.append(tables.t_ci95(per_seed))
    return xs, mean, ci


def _plot(rows: list[dict], path: Any, title: str, algorithms: Sequence[str]) -> None:
    fig, axes = plotting.new_figure((11.0, 4.2), ncols=2)
    panels = ((axes[0], "env_steps", "environment steps"),
              (axes[1], "wall_seconds", "wall-clock seconds (compile included)"))  # fmt: skip
    for ax, x, xlabel in panels:
        for algo in algorithms:
            xs, mean, ci = _binned_curve([r for r in rows if r["algorithm"] == algo], x)
            plotting.draw_band(ax, xs, mean, ci, LABELS[algo])
        plotting.finish_axes(ax, xlabel, "training cost per cycle", title if x == "env_steps"
                             else "", logx=x == "wall_seconds", logy=True)  # fmt: skip
    plotting.save(fig, path)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    def add(p):
        p.add_argument("--offpolicy-steps", type=int, default=None,
                       help="SAC/TD3 env steps (default 1e5 full, 1000 quick)")  # fmt: skip
        p.add_argument("--algorithms", nargs="+", choices=ALGORITHMS, default=list(ALGORITHMS),
                       help="the algorithms to train (default: all)")  # fmt: skip

    setup.configure_cpu()
    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    clock = setup.RunClock()
    algorithms = list(dict.fromkeys(args.algorithms))  # in the order given, once each
    name = NAME if set(algorithms) == set(ALGORITHMS) else "_".join([NAME, *algorithms])
    out = setup.out_dir(args, NAME)
    paths = setup.output_paths(out, name)
    b = budgets.algorithm_budget(args.quick, args.offpolicy_steps)
    cfgs = budgets.algorithm_configs(b, args.quick)
    scenario = paper_scenario(B_max=B_MAX)
    seeds = [args.seed + i for i in range(b["seeds"])]
    keys = jax.vmap(jax.random.key)(np.asarray(seeds))
    eval_key = jax.random.key(10_000 + args.seed)

    evals, results, timings, curves = [], [], {}, {}
    results.append(evaluate(scenario, "equal", eval_key, b["episodes"]))
    for algo in algorithms:
        config = cfgs[algo]
        t0 = time.perf_counter()
        states, metrics = agents.train_many(keys, scenario, config)
        metrics = jax.device_get(metrics)
        timings[algo] = time.perf_counter() - t0
        steps = int(np.asarray(metrics["env_steps"])[0, -1])
        if not args.quiet:
            print(f"[{algo}] {len(seeds)} seed(s) × {steps} steps in {timings[algo]:.1f} s "
                  f"({len(seeds) * steps / timings[algo]:.0f} agent-steps/s, compile incl.)",
                  flush=True)  # fmt: skip
        curves[algo] = metrics
        for i, seed in enumerate(seeds):
            bound = agents.as_scheme(agents.select_agent(states, i), config)
            r = evaluate(scenario, bound, eval_key, b["episodes"], name=f"{algo}_seed{seed}")
            results.append(r)
            evals.append({"algorithm": algo, "seed": seed, "env_steps": "eval",
                         "cost": r.cost_mean, "expected_cost": r.expected_cost,
                         "episode_return": None, "cost_ci95": r.cost_ci95,
                         "diverged": r.diverged})  # fmt: skip
    print(format_table(results, f"Final agents at B_max = {B_MAX / 1e3:g} kHz "
                                f"({b['episodes']} episodes, common key)"))  # fmt: skip

    curve = []
    for algo, metrics in curves.items():
        # the distilled agent fine-tunes with APG's program: its records follow its DAgger
        start = timings[algo] - timings["apg"] if algo == "apgd" and "apg" in timings else 0.0
        curve += _curve_rows(algo, seeds, metrics, timings[algo], start)
    write_csv(curve + evals, paths["csv"])
    _plot(curve, paths["png"], f"Training at B_max = {B_MAX / 1e3:g} kHz, mean ± 95% CI "
          f"over {len(seeds)} seed(s)", algorithms)  # fmt: skip
    payload = {
        "figure": name,
        "algorithms": algorithms,
        "configs": {k: dataclasses.asdict(cfgs[k]) for k in algorithms},
        "budgets": b,
        "seeds": seeds,
        "train_seconds": timings,
        "evaluation": [r.to_dict() | {"scheme": r.scheme} for r in results],
        "wall_seconds": clock.seconds(),
        "load_average_start": clock.load_start,
        "load_average_end": setup.load_average(),
        "scenario": scenario.to_dict(),
    }
    setup.write_json(paths["json"], payload)
    return payload


if __name__ == "__main__":
    main()
