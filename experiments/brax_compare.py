"""brax's own trainers (PPO, SAC, APG) on `SC3BraxEnv` next to sc3jax PPO, at equal env steps.

    python -m experiments.brax_compare [--quick] [--out DIR]

Paper default scenario (B_max = 50 kHz). Every agent is evaluated the same way: its
deterministic policy as an sc3jax `Scheme` through `sc3jax.evaluate.evaluate` (common
random numbers, same episodes). Wall time includes compilation. Writes
``brax_compare.csv`` / ``brax_compare.json`` into DIR (default runs/brax_compare) and prints
a table.
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402

from sc3jax import ppo  # noqa: E402
from sc3jax.brax_env import SC3BraxEnv, brax_scheme  # noqa: E402
from sc3jax.evaluate import evaluate  # noqa: E402
from sc3jax.scenario import paper_scenario  # noqa: E402

FIELDS = ("agent", "env_steps", "wall_s", "cost_mean", "cost_ci95", "diverged", "expected_cost")


def _row(agent: str, steps: int, wall: float, res) -> dict:
    return {
        "agent": agent,
        "env_steps": steps,
        "wall_s": round(wall, 2),
        "cost_mean": res.cost_mean,
        "cost_ci95": res.cost_ci95,
        "diverged": res.diverged,
        "expected_cost": res.expected_cost,
    }


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smoke-sized budgets")
    parser.add_argument("--out", default="runs/brax_compare")
    parser.add_argument("--steps", type=int, default=None, help="env steps per agent")
    parser.add_argument("--episodes", type=int, default=None, help="evaluation episodes")
    parser.add_argument("--skip", default="", help="comma list of agents to skip (sac,apg)")
    args = parser.parse_args(argv)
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
    cfg = ppo.PPOConfig(
        total_steps=steps,
        num_envs=num_envs,
        num_steps=num_steps,
        minibatch_size=256,
        reward="expected",
        reward_scale=0.1,
        normalize_obs=True,
    )
    t0 = time.perf_counter()
    state, _ = ppo.train(jax.random.PRNGKey(0), scenario, cfg)
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0
    res = evaluate(scenario, ppo.agent_scheme(state, cfg), eval_key, episodes, name="sc3jax_ppo")
    rows.append(_row("sc3jax_ppo", steps, wall, res))
    config["sc3jax_ppo"] = {k: getattr(cfg, k) for k in ("num_envs", "num_steps", "reward")}

    def brax_run(name, fn, **kw):
        t0 = time.perf_counter()
        make_policy, params, _ = fn(benv, **kw)
        jax.block_until_ready(params)
        wall = time.perf_counter() - t0
        res = evaluate(
            scenario, brax_scheme(make_policy(params, deterministic=True)), eval_key, episodes
        )
        rows.append(_row(name, kw.get("num_timesteps", steps), wall, res))
        config[name] = {k: v for k, v in kw.items() if isinstance(v, (int, float, str, bool))}

    from brax.training.agents.apg import train as apg
    from brax.training.agents.ppo import train as bppo
    from brax.training.agents.sac import train as sac

    brax_run(
        "brax_ppo",
        bppo.train,
        num_timesteps=steps,
        episode_length=H,
        num_envs=num_envs,
        batch_size=64 if args.quick else 256,
        num_minibatches=4 if args.quick else 8,
        unroll_length=H,
        num_updates_per_batch=4,
        discounting=0.99,
        learning_rate=3e-4,
        entropy_cost=1e-3,
        normalize_observations=True,
        num_evals=1,
        num_eval_envs=16,
        seed=0,
    )
    if "sac" not in skip:
        sac_steps = min(steps, 8_192 if args.quick else 100_000)
        brax_run(
            "brax_sac",
            sac.train,
            num_timesteps=sac_steps,
            episode_length=H,
            num_envs=8,
            batch_size=128,
            min_replay_size=1_000,
            max_replay_size=100_000,
            grad_updates_per_step=1,
            discounting=0.99,
            learning_rate=3e-4,
            normalize_observations=True,
            num_evals=1,
            num_eval_envs=16,
            seed=0,
        )
    if "apg" not in skip:
        apg_envs, updates = 16, (16 if args.quick else 200)
        t_apg = apg_envs * H * updates
        t0 = time.perf_counter()
        make_policy, params, _ = apg.train(
            benv,
            episode_length=H,
            policy_updates=updates,
            horizon_length=H,
            num_envs=apg_envs,
            num_evals=1,
            num_eval_envs=16,
            learning_rate=1e-4,
            normalize_observations=True,
            seed=0,
        )
        jax.block_until_ready(params)
        wall = time.perf_counter() - t0
        res = evaluate(
            scenario, brax_scheme(make_policy(params, deterministic=True)), eval_key, episodes
        )
        rows.append(_row("brax_apg", t_apg, wall, res))
        config["brax_apg"] = {"num_envs": apg_envs, "policy_updates": updates, "lr": 1e-4}

    for name in ("equal", "sensing"):
        res = evaluate(scenario, name, eval_key, episodes, name=name)
        rows.append(_row(name, 0, 0.0, res))

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "brax_compare.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    (out / "brax_compare.json").write_text(
        json.dumps({"rows": rows, "config": config, "scenario": scenario.to_dict()}, indent=1)
    )
    print(f"{'agent':<12} {'env_steps':>10} {'wall_s':>8} {'cost':>10} {'±ci95':>8} {'div':>6}")
    for r in rows:
        print(
            f"{r['agent']:<12} {r['env_steps']:>10} {r['wall_s']:>8.1f} {r['cost_mean']:>10.2f} "
            f"{r['cost_ci95']:>8.2f} {r['diverged']:>6.3f}"
        )
    return rows


if __name__ == "__main__":
    main()
