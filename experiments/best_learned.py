"""Is the learned allocator the best causal scheme? APG against greedy and mpc, per seed.

    python -m experiments.best_learned [--quick] [--out DIR] [--seed 0]
        [--groups paper T2ms p-1dBW k10] [--seeds 3] [--episodes 1000]
        [--k10-episodes 300] [--k10-b-max 75 100 150 200] [--steps 400000] [--num-envs 64]
        [--distill-steps 0] [--anneal-lr] [--no-bound] [--reference-cache DIR]

For every point of the groups below, `--seeds` APG agents (`agents.APGConfig`, the
defaults but `--steps` env steps over `--num-envs` environments per gradient step;
training seeds `--seed` + i) are trained in one vmapped program per group, then each
seed and the schemes `greedy`, `mpc` and `prescient` (the non-causal bound) are
evaluated on the same `--episodes` episodes (evaluation key `--seed` + 1, never a
training key). Reported per point and seed: the paired difference seed − greedy and
seed − mpc (mean, 95% CI, verdict), and every scheme's gap to prescient.
With `--distill-steps N`, also "apgd": each seed distilled from mpc (`apg.distill`, N
DAgger steps) then fine-tuned with the analytic gradient for the same `--steps`
(`APGConfig(distill_steps=N)`, what `sc3jax train --distill-steps N` trains).
`--anneal-lr` decays every agent's step size linearly to 0 (`APGConfig(anneal_lr=True)`).
`--no-bound` leaves prescient out (its gap columns are then empty).

Every evaluation splits its episodes over the CPU cores (`split_episodes=True`). The
references are evaluated once per point (`evaluation.evaluate_many`: prescient's
greedy and mpc are its own start episodes) and kept in `--reference-cache` (default
DIR/references): a rerun with other APG settings on the same points, key and episodes
reads them back (one file per point, named by a hash of the scenario, schemes, their
settings, key and episodes; its rows' hash and the versions checked, as a sweep's chunks)
instead of running the planners again (at K = 10 they are most of the time).

Groups (model §5): "paper" B_max ∈ {20, 30, 40, 50, 60, 80, 100} kHz on the paper
default ("paper100": its 100 kHz point alone); "T2ms" T = 2 ms and "p-1dBW" p = −1 dBW,
both at 50 kHz; "k10" the K = n = 10 system at B_max ∈ {75, 100, 150, 200} kHz with
`--k10-episodes` episodes (mpc costs ~25 ms per env-cycle there, experiments/k10.py) and
`--k10-b-max` kHz.
Writes best_learned.{csv,json} to DIR (runs/best_learned).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from typing import Any

from experiments import setup, sweeps
from sc3jax.agents import APGConfig

NAME = "best_learned"
GROUPS: dict[str, dict[str, Any]] = {
    "paper": {"axes": {"B_max": (20e3, 30e3, 40e3, 50e3, 60e3, 80e3, 100e3)}},
    "paper100": {"axes": {"B_max": (100e3,)}},  # the paper point where APG ties mpc
    "T2ms": {"axes": {"T": (2e-3,), "B_max": (50e3,)}},
    "p-1dBW": {"axes": {"p_dbw": (-1.0,), "B_max": (50e3,)}},
    "k10": {"axes": {"B_max": (75e3, 100e3, 150e3, 200e3)}, "system": "k10"},
}
QUICK_AXES = {"paper": {"B_max": (50e3,)}, "k10": {"B_max": (100e3,)},
              **{n: GROUPS[n]["axes"] for n in ("paper100", "T2ms", "p-1dBW")}}  # fmt: skip
QUICK = {"seeds": 2, "episodes": 16, "k10_episodes": 8, "steps": 2048, "distill_steps": 0,
         "num_envs": APGConfig.num_envs}  # fmt: skip
FULL = {"seeds": 3, "episodes": 1000, "k10_episodes": 300, "steps": 400_000,
        "distill_steps": 0, "num_envs": APGConfig.num_envs}  # fmt: skip
REFERENCES = ("greedy", "mpc")
BOUND = "prescient"


def _parse(argv: Sequence[str] | None):
    def add(p):
        p.add_argument("--groups", nargs="+", default=list(GROUPS), choices=list(GROUPS))
        p.add_argument(
            "--no-bound",
            action="store_true",
            help="leave prescient out (no gaps; it dominates the time at K = 10)",
        )
        p.add_argument("--anneal-lr", action="store_true", help="APGConfig(anneal_lr=True)")
        sweeps.add_reference_cache_arg(p)
        p.add_argument("--k10-b-max", type=float, nargs="+", default=None, metavar="KHZ",
                       help="the k10 group's budgets (default 75 100 150 200)")  # fmt: skip
        for name in FULL:
            p.add_argument("--" + name.replace("_", "-"), type=int, default=None)

    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    budget = QUICK if args.quick else FULL
    for name, value in budget.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
        low = 2 if "episodes" in name else 0 if name == "distill_steps" else 1
        if getattr(args, name) < low:
            setup.usage_error(NAME, f"--{name.replace('_', '-')}: must be >= {low}")
    sweeps.check_reference_cache(NAME, args.reference_cache)
    if args.k10_b_max is not None and not all(0 < khz < float("inf") for khz in args.k10_b_max):
        setup.usage_error(NAME, "--k10-b-max: every budget must be a finite number of kHz > 0")
    args.config = apg_config(args)
    return args


def apg_config(args: argparse.Namespace) -> APGConfig:
    """The agents' `APGConfig` (--steps, --num-envs, --anneal-lr), checked before anything
    runs: a bad combination is a usage error naming the flags."""
    try:
        return APGConfig(total_steps=args.steps, num_envs=args.num_envs, anneal_lr=args.anneal_lr)
    except ValueError as err:
        setup.usage_error(NAME, f"--steps / --num-envs: {err}")


def group_axes(name: str, args) -> dict[str, tuple[float, ...]]:
    """The grid axes of group `name`: its own, the quick ones, or `--k10-b-max` (kHz)."""
    if name == "k10" and args.k10_b_max is not None:
        return {"B_max": tuple(khz * 1e3 for khz in args.k10_b_max)}
    return QUICK_AXES[name] if args.quick else GROUPS[name]["axes"]


def group_scenarios(args) -> dict[str, tuple[list[dict[str, Any]], list[Any]]]:
    """Every group's (points, validated scenarios), built before anything trains: a
    budget the compute dtype cannot hold is a usage error naming --k10-b-max."""
    from sc3jax.evaluation.sweep import Grid

    out = {}
    for name in args.groups:
        grid = Grid(axes=group_axes(name, args), system=GROUPS[name].get("system", "paper"))
        try:
            out[name] = (grid.points(), [grid.scenario(p) for p in grid.points()])
        except ValueError as err:
            setup.usage_error(NAME, f"--k10-b-max: {err}")
    return out


def _group_rows(name: str, points: list[dict[str, Any]], scenarios: list[Any], args,
                budget: dict[str, Any]) -> list[dict[str, Any]]:  # fmt: skip
    """Train the group's agents (one program), evaluate them and the references."""
    import jax

    from sc3jax import agents
    from sc3jax.evaluation import evaluate, paired_difference
    from sc3jax.evaluation.evaluate import paired_verdict
    from sc3jax.loop.scenario import stack

    episodes = args.k10_episodes if name == "k10" else args.episodes
    config = args.config
    seeds = args.seeds
    keys = jax.random.split(jax.random.key(args.seed), seeds)
    all_keys = jax.numpy.tile(keys, len(points))
    stacked = stack([s for s in scenarios for _ in range(seeds)])
    with setup.Timer() as train_timer:
        states, metrics = agents.train_many(all_keys, stacked, config)
        jax.block_until_ready(metrics)
    print(f"[{name}] trained {len(points)} x {seeds} APG agents in {train_timer.seconds:.0f} s",
          flush=True)  # fmt: skip
    learned = [("apg", states)]
    if args.distill_steps:
        with setup.Timer() as distill_timer:
            distilled = dataclasses.replace(config, distill_steps=args.distill_steps)
            learned.append(("apgd", jax.block_until_ready(
                agents.train_many(all_keys, stacked, distilled)[0])))  # fmt: skip
        print(
            f"[{name}] distilled mpc ({args.distill_steps} steps) and fine-tuned "
            f"{len(points)} x {seeds} agents in {distill_timer.seconds:.0f} s",
            flush=True,
        )
    eval_seed = args.seed + 1  # the agents' and the references' episodes
    eval_key = jax.random.key(eval_seed)
    rows, reused = [], 0
    for i, (point, scenario) in enumerate(zip(points, scenarios, strict=True)):
        evaluated = REFERENCES if args.no_bound else (*REFERENCES, BOUND)
        with setup.Timer() as t:
            refs, read = sweeps.cached_references(scenario, evaluated, eval_seed, episodes,
                                                  args.cache)  # fmt: skip
        reused += read
        bound = None if args.no_bound else refs[BOUND].cost_mean
        for r in evaluated:
            rows.append({"group": name, **point, "scheme": r, "cost_mean": refs[r].cost_mean,
                         "cost_ci95": refs[r].cost_ci95, "diverged": refs[r].diverged,
                         "gap_to_prescient": _gap(refs[r].cost_mean, bound),
                         "episodes": episodes})  # fmt: skip
        for label, trained in learned:
            for j in range(seeds):
                state = agents.select_agent(trained, i * seeds + j)
                scheme = agents.as_scheme(state, config, f"{label}_seed{j}")
                result = evaluate(scenario, scheme, eval_key, episodes, split_episodes=True)
                row = {"group": name, **point, "scheme": f"{label}_seed{j}",
                       "cost_mean": result.cost_mean, "cost_ci95": result.cost_ci95,
                       "diverged": result.diverged, "episodes": episodes,
                       "gap_to_prescient": _gap(result.cost_mean, bound)}  # fmt: skip
                for r in REFERENCES:
                    d = paired_difference(result, refs[r])
                    row[f"vs_{r}_mean"], row[f"vs_{r}_ci95"] = d.diff_mean, d.diff_ci95
                    row[f"vs_{r}"] = paired_verdict(d.diff_mean, d.diff_ci95)
                rows.append(row)
            verdicts = [(row["vs_greedy"], row["vs_mpc"]) for row in rows[-seeds:]]
            print(f"[{name}] {point}: greedy {refs['greedy'].cost_mean:.4g}, mpc "
                  f"{refs['mpc'].cost_mean:.4g}, prescient {bound}, {label} seeds "
                  f"{[round(r['cost_mean'], 4) for r in rows[-seeds:]]} vs (greedy, mpc) "
                  f"{verdicts} ({t.seconds:.0f} s references{', read back' if read else ''})",
                  flush=True)  # fmt: skip
    budget[name] = {"points": len(points), "episodes": episodes,
                    "train_seconds": train_timer.seconds, "references_read": reused}  # fmt: skip
    return rows


def _gap(cost: float, bound: float | None) -> float | None:
    """A scheme's gap to the bound (None, an empty CSV field, without the bound)."""
    return None if bound is None else cost - bound


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = _parse(argv)
    setup.configure_cpu()  # one device per core: `train_many` shards the agents over them
    groups = group_scenarios(args)
    clock = setup.RunClock()
    out = setup.out_dir(args, NAME)
    args.cache = sweeps.reference_cache_dir(args, out)
    budget: dict[str, Any] = {"seeds": args.seeds, "steps": args.steps,
                              "apg": dataclasses.asdict(args.config)}  # fmt: skip
    rows = [row for name, (points, scenarios) in groups.items()
            for row in _group_rows(name, points, scenarios, args, budget)]  # fmt: skip
    paths = setup.output_paths(out, NAME)
    setup.write_rows_csv(paths["csv"], rows)
    learned = [r for r in rows if r["scheme"].startswith("apg_")]
    summary = {r: sum(x[f"vs_{r}"] == "beats" for x in learned) for r in REFERENCES}
    payload = {"rows": rows, "beats": summary, "agents": len(learned),
               "run": clock.info(args.quick, budget), "seed": args.seed}  # fmt: skip
    setup.write_json(paths["json"], payload)
    print(f"APG beats greedy for {summary['greedy']} and mpc for {summary['mpc']} of "
          f"{len(learned)} (point, seed) pairs; wrote {paths['csv']}")  # fmt: skip
    return payload


if __name__ == "__main__":
    main()
