"""Hyperparameter search for PPO at B_max = 50 kHz, and its winner against `tuned`.

    python -m experiments.tune_ppo [--quick] [--out DIR] [--seed 0]
        [--batches 3] [--batch-size 8] [--steps 400000] [--episodes 200]
        [--final-seeds 3] [--final-episodes 1000]

1. `sc3jax.evaluation.tuning.tune` from the "tuned" preset over `tuning.PPO_SPACE`:
   `--batches` optuna steps of `--batch-size` trials, each trial one seed of `--steps`
   env steps, evaluated on `--episodes` episodes (eval seed 0). Every step is one
   vmapped program.
2. The search's costs are selection-biased, so the winner and `tuned` are then trained
   on `--final-seeds` fresh seeds (the search's seed + 1000) and evaluated on
   `--final-episodes` fresh draws (eval seed 1), with the paired difference (winner −
   tuned over the seed × episode pairs: seed i of each on the same draws; 95% CI) and
   its verdict.
Writes tune_ppo.{json,csv} (every trial; the final comparison) to DIR (runs/tune_ppo).
"""

from __future__ import annotations

import csv
import dataclasses
from collections.abc import Sequence
from typing import Any

from experiments import setup
from sc3jax.files import atomic_target

NAME = "tune_ppo"
QUICK = {"batches": 2, "batch_size": 2, "steps": 512, "episodes": 8, "final_seeds": 1,
         "final_episodes": 16}  # fmt: skip
FULL = {"batches": 3, "batch_size": 8, "steps": 400_000, "episodes": 200, "final_seeds": 3,
        "final_episodes": 1000}  # fmt: skip
#: Training seeds of the final comparison: fresh, not the search's.
FINAL_SEED_OFFSET = 1000


def _parse(argv: Sequence[str] | None):
    def add(p):
        for name in FULL:
            p.add_argument("--" + name.replace("_", "-"), type=int, default=None)

    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    for name, value in (QUICK if args.quick else FULL).items():
        if getattr(args, name) is None:
            setattr(args, name, value)
        if getattr(args, name) < 1:
            setup.usage_error(NAME, f"--{name.replace('_', '-')}: must be >= 1")
    return args


def _config(args, **fields: Any):
    from sc3jax.agents import ppo

    quick = {"num_steps": 256, "minibatch_size": 128, "epochs": 2} if args.quick else {}
    return ppo.PPOConfig(**{**ppo.PRESETS["tuned"], "total_steps": args.steps, **quick,
                            **fields})  # fmt: skip


def _final(scenario, configs: dict[str, Any], args) -> dict[str, Any]:
    """Train each config on the fresh seeds, evaluate on fresh draws, pair winner − tuned."""
    import jax

    from sc3jax import agents
    from sc3jax.evaluation import evaluate, pooled
    from sc3jax.evaluation.evaluate import paired_difference

    keys = jax.random.split(jax.random.key(args.seed + FINAL_SEED_OFFSET), args.final_seeds)
    eval_key = jax.random.PRNGKey(1)
    results = {}
    for name, config in configs.items():
        states, _ = agents.train_many(keys, scenario, config)
        seeds = [evaluate(scenario, agent, eval_key, episodes=args.final_episodes)
                 for agent in agents.seed_schemes(states, config, name)]  # fmt: skip
        results[name] = pooled(name, seeds)
    diff = paired_difference(results["winner"], results["tuned"])
    return {"results": {k: r.to_dict() for k, r in results.items()},
            "winner_minus_tuned": {**diff.to_dict(), "verdict": diff.verdict}}  # fmt: skip


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = _parse(argv)
    setup.configure_cpu(sharded=False)
    clock = setup.RunClock()
    out = setup.out_dir(args, NAME)
    from sc3jax import paper_scenario
    from sc3jax.evaluation import tuning

    scenario = paper_scenario(B_max=50e3)
    base = _config(args)
    result = tuning.tune(scenario, base, tuning.PPO_SPACE, batches=args.batches,
                         batch_size=args.batch_size, seeds=1, episodes=args.episodes,
                         seed=args.seed, eval_seed=0,
                         on_batch=lambda step, done: print(
                             f"step {step + 1}/{args.batches}: best of this step "
                             f"{min(t['cost'] for t in done):.4g}", flush=True))  # fmt: skip
    best = result.best
    print(f"search winner (trial {best['number']}, cost {best['cost']:.4g} on the search's "
          f"draws): {best['params']}")  # fmt: skip
    final = _final(scenario, {"winner": _config(args, **best["params"]), "tuned": base}, args)
    diff = final["winner_minus_tuned"]
    for name, r in final["results"].items():
        print(f"{name:>7}: {r['cost_mean']:.4g} ± {r['cost_ci95']:.2g}")
    print(f"winner − tuned: {diff['diff_mean']:.4g} ± {diff['diff_ci95']:.2g} ({diff['verdict']})")
    paths = setup.output_paths(out, NAME)
    with atomic_target(paths["csv"]) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["number", *tuning.PPO_SPACE, "cost"])
        for t in result.trials:
            writer.writerow([t["number"], *(t["params"][n] for n in tuning.PPO_SPACE), t["cost"]])
    setup.write_json(paths["json"], {"figure": NAME, "config": {
        "args": {k: getattr(args, k) for k in (*FULL, "seed", "quick")},
        "base": dataclasses.asdict(base), "space": tuning.PPO_SPACE,
        **clock.info(args.quick, {})}, "trials": result.trials, "best": best, **final})  # fmt: skip
    print(f"wrote {paths['csv']} and {paths['json']} in {clock.seconds():.0f} s")
    return {"best": best, **final}


if __name__ == "__main__":
    main()
