"""brax's own trainers (PPO, SAC, APG) on `SC3BraxEnv` next to sc3jax PPO, at equal env steps.

    python -m experiments.brax_compare [--quick] [--out DIR]

Paper default scenario (B_max = 50 kHz). Every agent is evaluated the same way: its
deterministic policy as an sc3jax `Scheme` through `sc3jax.evaluation.evaluate` (common
random numbers, same episodes). Wall time includes compilation. Writes
``brax_compare.csv`` / ``brax_compare.json`` into DIR (default runs/brax_compare) and prints
a table (measured results: README "Results"). Needs brax (`pip install -e ".[interop]"`).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax

from experiments import setup
from sc3jax import agents, paper_scenario
from sc3jax.agents import ppo
from sc3jax.evaluation import evaluate
from sc3jax.evaluation.sweep import write_csv

FIELDS = ("agent", "env_steps", "wall_s", "cost_mean", "cost_ci95", "diverged", "expected_cost")


def _row(agent: str, steps: int, wall: float, res) -> dict:
    values = (agent, steps, round(wall, 2), res.cost_mean, res.cost_ci95, res.diverged,
              res.expected_cost)  # fmt: skip
    return dict(zip(FIELDS, values, strict=True))


def _scalars(kw: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in kw.items() if isinstance(v, (int, float, str, bool))}


def main(argv: Sequence[str] | None = None) -> list[dict]:
    setup.configure_cpu(sharded=False)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smoke-sized budgets")
    parser.add_argument("--out", default="runs/brax_compare")
    parser.add_argument("--steps", type=int, default=None, help="env steps per agent")
    parser.add_argument("--episodes", type=int, default=None, help="evaluation episodes")
    parser.add_argument("--skip", default="", help="comma list of agents to skip (sac,apg)")
    args = parser.parse_args(argv)

    from brax.training.agents.apg import train as apg
    from brax.training.agents.ppo import train as bppo
    from brax.training.agents.sac import train as sac

    from sc3jax.compat.brax import SC3BraxEnv, brax_scheme

    steps = args.steps or (8_192 if args.quick else 400_000)
    episodes = args.episodes or (64 if args.quick else 1000)
    skip = set(filter(None, args.skip.split(",")))
    scenario = paper_scenario()  # B_max = 50 kHz
    H = scenario.horizon
    eval_key = jax.random.PRNGKey(12345)
    benv = SC3BraxEnv(scenario, reward="expected", reward_scale=0.1)
    rows: list[dict] = []
    config: dict = {"steps": steps, "episodes": episodes, "horizon": H}

    # sc3jax PPO (the repository's "tuned" options).
    num_envs = 8 if args.quick else 16
    num_steps = 256 if args.quick else 1024
    cfg = ppo.PPOConfig(**ppo.PRESETS["tuned"], total_steps=steps, num_envs=num_envs,
                        num_steps=num_steps, minibatch_size=256)  # fmt: skip
    t0 = time.perf_counter()
    state, _ = agents.train(jax.random.PRNGKey(0), scenario, cfg)
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0
    res = evaluate(scenario, agents.agent_scheme(state, cfg), eval_key, episodes, name="sc3jax_ppo")
    rows.append(_row("sc3jax_ppo", steps, wall, res))
    config["sc3jax_ppo"] = {k: getattr(cfg, k) for k in ("num_envs", "num_steps", "reward")}

    shared = {"episode_length": H, "normalize_observations": True, "num_evals": 1,
              "num_eval_envs": 16, "seed": 0}  # fmt: skip

    def brax_run(name: str, fn: Callable, env_steps: int, record: dict | None, **kw: Any):
        """Train with brax's `fn`, evaluate its deterministic policy, add the row and
        `record` (default: the scalar options) to the config."""
        t0 = time.perf_counter()
        make_policy, params, _ = fn(benv, **shared, **kw)
        jax.block_until_ready(params)
        wall = time.perf_counter() - t0
        policy = brax_scheme(make_policy(params, deterministic=True))
        rows.append(_row(name, env_steps, wall, evaluate(scenario, policy, eval_key, episodes)))
        config[name] = _scalars({**kw, **shared}) if record is None else record

    # brax PPO and SAC: the same discount and learning rate
    rl = {"discounting": 0.99, "learning_rate": 3e-4}
    brax_run("brax_ppo", bppo.train, steps, None, num_timesteps=steps, num_envs=num_envs,
             batch_size=64 if args.quick else 256, num_minibatches=4 if args.quick else 8,
             unroll_length=H, num_updates_per_batch=4, entropy_cost=1e-3, **rl)  # fmt: skip
    if "sac" not in skip:
        sac_steps = min(steps, 8_192 if args.quick else 100_000)
        brax_run("brax_sac", sac.train, sac_steps, None, num_timesteps=sac_steps, num_envs=8,
                 batch_size=128, min_replay_size=1_000, max_replay_size=100_000,
                 grad_updates_per_step=1, **rl)  # fmt: skip
    if "apg" not in skip:
        apg_envs, updates = 16, (16 if args.quick else 200)
        brax_run("brax_apg", apg.train, apg_envs * H * updates,
                 {"num_envs": apg_envs, "policy_updates": updates, "lr": 1e-4},
                 policy_updates=updates, horizon_length=H, num_envs=apg_envs,
                 learning_rate=1e-4)  # fmt: skip

    for name in ("equal", "sensing"):
        res = evaluate(scenario, name, eval_key, episodes, name=name)
        rows.append(_row(name, 0, 0.0, res))

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / "brax_compare.csv")
    setup.write_json(out / "brax_compare.json",
                     {"rows": rows, "config": config, "scenario": scenario.to_dict()})  # fmt: skip
    print(f"{'agent':<12} {'env_steps':>10} {'wall_s':>8} {'cost':>10} {'±ci95':>8} {'div':>6}")
    for r in rows:
        print(
            f"{r['agent']:<12} {r['env_steps']:>10} {r['wall_s']:>8.1f} {r['cost_mean']:>10.2f} "
            f"{r['cost_ci95']:>8.2f} {r['diverged']:>6.3f}"
        )
    return rows


if __name__ == "__main__":
    main()
