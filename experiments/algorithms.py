"""PPO vs SAC vs TD3 at B_max = 40 kHz: training curves and a common final evaluation.

    python -m experiments.algorithms [--quick] [--out DIR] [--seed 0] [--offpolicy-steps N]

Training curves: the mean training cost per cycle (mean c_t over the env steps of each
PPO update / each off-policy logging cycle, exploration included) against env steps,
mean ± 95% Student-t CI over seeds. Each final agent is then evaluated by the common
evaluator (deterministic action, full-horizon episodes, the same evaluation key for every
agent, and for the `equal` reference).

Budgets: full mode trains 3 seeds each; PPO 4e5 env steps (the paper's); SAC and TD3
1e5 env steps. SAC/TD3 do one gradient step (batch 256, five networks) per env step:
measured on 2 shared CPU cores (load 3–5) ≈ 180 steps/s (SAC) and ≈ 335 steps/s (TD3)
for one agent, ≈ 260 agent-steps/s for 3 SAC seeds vmapped, so 4e5 steps × 3 seeds
would take ~1.3 h for SAC alone; 1e5 steps (≈ 20 min SAC, ≈ 10 min TD3) is the budget
at which off-policy methods are usually compared (sample efficiency). Quick
mode: 1 seed, ~1000 env steps each, 16 evaluation episodes.

Outputs (in --out, default runs/algorithms): algorithms.csv (algorithm, seed, env_steps,
cost, expected_cost, episode_return per record; then rows with env_steps "eval" holding
the evaluation), algorithms.png, algorithms.json (configs, scenario, budgets, timings,
evaluation).
"""

from __future__ import annotations

import csv
import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from experiments import common  # sets XLA_FLAGS before JAX starts (imported first)
from sc3jax import offpolicy, ppo
from sc3jax import scenario as sc
from sc3jax.evaluate import evaluate, evaluate_agent, format_table

NAME = "algorithms"
B_MAX = 40e3
ALGORITHMS = ("ppo", "sac", "td3")
LABELS = {"ppo": "PPO (tuned)", "sac": "SAC", "td3": "TD3"}


def budgets(quick: bool, offpolicy_steps: int | None = None) -> dict[str, Any]:
    if quick:
        return {"seeds": 1, "ppo_steps": 1024, "offpolicy_steps": offpolicy_steps or 1000,
                "log_every": 250, "episodes": 16}  # fmt: skip
    return {"seeds": 3, "ppo_steps": 400_000, "offpolicy_steps": offpolicy_steps or 100_000,
            "log_every": 2000, "episodes": 1000}  # fmt: skip


def configs(b: dict[str, Any], quick: bool) -> dict[str, Any]:
    ppo_extra = {"num_steps": 256, "minibatch_size": 128, "epochs": 2} if quick else {}
    shared = {"total_steps": b["offpolicy_steps"], "log_every": b["log_every"],
              **offpolicy.PRESETS["tuned"]}  # fmt: skip
    return {
        "ppo": ppo.PPOConfig(**ppo.PRESETS["tuned"], total_steps=b["ppo_steps"], **ppo_extra),
        # α starts at 0.1 ("auto_0.1"): with rewards ≈ −1 per cycle (scale 0.1) SB3's α = 1
        # lets the entropy bonus dominate the return for the first ~1e4 steps.
        "sac": offpolicy.SACConfig(**shared, ent_coef_init=0.1),
        "td3": offpolicy.TD3Config(**shared),
    }


def _curve_rows(algo: str, seeds: Sequence[int], metrics: dict) -> list[dict]:
    rows = []
    steps = np.asarray(metrics["env_steps"])
    for i, seed in enumerate(seeds):
        for j in range(steps.shape[1]):
            rows.append({"algorithm": algo, "seed": seed, "env_steps": int(steps[i, j]),
                         "cost": float(metrics["cost"][i, j]),
                         "expected_cost": float(metrics["expected_cost"][i, j]),
                         "episode_return": float(metrics["episode_return"][i, j])})  # fmt: skip
    return rows


def _plot(rows: list[dict], path: Any, title: str) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for algo in ALGORITHMS:
        pts = [r for r in rows if r["algorithm"] == algo]
        xs = sorted({r["env_steps"] for r in pts})
        ys = [[r["cost"] for r in pts if r["env_steps"] == x] for x in xs]
        mean = np.array([np.nanmean(y) for y in ys])
        ci = np.array([common.t_ci95(y) for y in ys])
        ax.plot(xs, mean, label=LABELS[algo])
        ax.fill_between(xs, mean - ci, mean + ci, alpha=0.25)
    ax.set_yscale("log")
    common.finish_axes(ax, "environment steps", "training cost per cycle", title, logy=True)
    common.save(fig, path)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    def add(p):
        p.add_argument("--offpolicy-steps", type=int, default=None,
                       help="SAC/TD3 env steps (default 1e5 full, 1000 quick)")  # fmt: skip

    import jax

    args = common.parse_args(__doc__.splitlines()[0], argv, add)
    started, load_start = time.perf_counter(), common.load_average()
    out = common.out_dir(args, NAME)
    paths = common.output_paths(out, NAME)
    b = budgets(args.quick, args.offpolicy_steps)
    cfgs = configs(b, args.quick)
    scenario = sc.paper_scenario(B_max=B_MAX)
    seeds = [args.seed + i for i in range(b["seeds"])]
    keys = jax.vmap(jax.random.key)(np.asarray(seeds))
    eval_key = jax.random.key(10_000 + args.seed)

    rows, results, timings = [], [], {}
    results.append(evaluate(scenario, "equal", eval_key, b["episodes"]))
    for algo in ALGORITHMS:
        config = cfgs[algo]
        trainer = ppo.train_many if algo == "ppo" else offpolicy.train_many
        t0 = time.perf_counter()
        states, metrics = trainer(keys, scenario, config)
        metrics = jax.device_get(metrics)
        timings[algo] = time.perf_counter() - t0
        steps = int(np.asarray(metrics["env_steps"])[0, -1])
        if not args.quiet:
            print(f"[{algo}] {len(seeds)} seed(s) × {steps} steps in {timings[algo]:.1f} s "
                  f"({len(seeds) * steps / timings[algo]:.0f} agent-steps/s, compile incl.)",
                  flush=True)  # fmt: skip
        rows += _curve_rows(algo, seeds, metrics)
        for i, seed in enumerate(seeds):
            state = jax.tree.map(lambda x, i=i: x[i], states)
            name = f"{algo}_seed{seed}"
            if algo == "ppo":
                r = evaluate_agent(scenario, state, config, eval_key, b["episodes"], name)
            else:
                r = offpolicy.evaluate_offpolicy(
                    scenario, state, config, eval_key, b["episodes"], name
                )
            results.append(r)
            rows.append({"algorithm": algo, "seed": seed, "env_steps": "eval",
                         "cost": r.cost_mean, "expected_cost": r.expected_cost,
                         "episode_return": float("nan"), "cost_ci95": r.cost_ci95,
                         "diverged": r.diverged})  # fmt: skip
    print(format_table(results, f"Final agents at B_max = {B_MAX / 1e3:g} kHz "
                                f"({b['episodes']} episodes, common key)"))  # fmt: skip

    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    with open(paths["csv"], "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    curve = [r for r in rows if r["env_steps"] != "eval"]
    _plot(curve, paths["png"], f"Training at B_max = {B_MAX / 1e3:g} kHz, mean ± 95% CI "
          f"over {len(seeds)} seed(s)")  # fmt: skip
    payload = {
        "figure": NAME,
        "configs": {k: dataclasses.asdict(v) for k, v in cfgs.items()},
        "budgets": b,
        "seeds": seeds,
        "train_seconds": timings,
        "evaluation": [r.to_dict() | {"scheme": r.scheme} for r in results],
        "wall_seconds": time.perf_counter() - started,
        "load_average_start": load_start,
        "load_average_end": common.load_average(),
        "scenario": scenario.to_dict(),
    }
    common.write_json(paths["json"], payload)
    return payload


if __name__ == "__main__":
    main()
