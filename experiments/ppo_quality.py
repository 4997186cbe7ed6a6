"""Quality check of the PPO agent (model §4): train at the paper settings, then compare the
deterministic policy's mean per-cycle cost with equal allocation.

    python -m experiments.ppo_quality [--B-max 50e3] [--seeds 0 1] [--reward sampled]
        [--reward-scale 1.0] [--normalize-obs] [--network three_path] [--total-steps 400000]

Evaluation: `--episodes` (1000) episodes × the horizon (40) cycles, env.reset + lax.scan
of wrappers.step with the mean action, no early termination; every scheme sees the same keys.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from experiments import setup
from sc3jax import Scenario, agents, env, paper_scenario, wrappers
from sc3jax.agents import ppo
from sc3jax.loop.reward import REWARDS


def evaluate(actor, scenario: Scenario, key: jax.Array, episodes: int) -> dict[str, float]:
    """Mean per-cycle cost (and its 95% CI half-width, and the diverged fraction) of
    `actor(obs) -> action` over `episodes` full-horizon episodes."""

    def episode(k):
        k0, k1 = jax.random.split(k)
        state, obs = env.reset(k0, scenario)

        def body(c, kk):
            state, obs = c
            state, obs, _, _, info = wrappers.step(kk, state, actor(obs), scenario)
            return (state, obs), info["cost"]

        (state, _), costs = jax.lax.scan(body, (state, obs), jax.random.split(k1, scenario.horizon))
        return costs.mean(), state.diverged

    cost, diverged = jax.jit(jax.vmap(episode))(jax.random.split(key, episodes))
    cost = np.asarray(cost)
    return {
        "cost": float(cost.mean()),
        "ci95": float(1.96 * cost.std(ddof=1) / np.sqrt(len(cost))),
        "diverged": float(np.mean(diverged)),
    }


def main(argv: Sequence[str] | None = None) -> None:
    setup.configure_cpu(sharded=False)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--B-max", type=float, default=50e3)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--reward", default="sampled", choices=REWARDS)
    p.add_argument("--reward-scale", type=float, default=1.0)
    p.add_argument("--normalize-obs", action="store_true")
    p.add_argument("--network", default="three_path")
    p.add_argument("--total-steps", type=int, default=400_000)
    p.add_argument("--num-envs", type=int, default=1)
    p.add_argument("--num-steps", type=int, default=2048)
    p.add_argument("--minibatch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--episodes", type=int, default=1000)
    args = p.parse_args(argv)

    scenario = paper_scenario(B_max=args.B_max)
    config = ppo.PPOConfig(
        total_steps=args.total_steps,
        num_envs=args.num_envs,
        num_steps=args.num_steps,
        minibatch_size=args.minibatch_size,
        learning_rate=args.lr,
        network=args.network,
        reward=args.reward,
        reward_scale=args.reward_scale,
        normalize_obs=args.normalize_obs,
    )
    eval_key = jax.random.key(12345)
    K = scenario.num_sensors
    r = evaluate(lambda o: jnp.zeros((K,)), scenario, eval_key, args.episodes)
    print(f"     equal: cost {r['cost']:.3f} ± {r['ci95']:.3f}  diverged {r['diverged']:.3f}")
    keys = jax.vmap(jax.random.key)(jnp.asarray(args.seeds))
    t0 = time.time()
    states, metrics = agents.train_many(keys, scenario, config)
    jax.block_until_ready(metrics)
    print(f"trained {len(args.seeds)} seed(s) in {time.time() - t0:.1f} s; {config}")
    for i, seed in enumerate(args.seeds):
        state = agents.select_agent(states, i)
        m = {k: np.asarray(v[i]) for k, v in metrics.items()}
        r = evaluate(agents.make_actor(state, config), scenario, eval_key, args.episodes)
        n = len(m["cost"])
        q = max(n // 10, 1)
        print(
            f"  seed {seed}: eval cost {r['cost']:.3f} ± {r['ci95']:.3f} diverged "
            f"{r['diverged']:.3f} | train cost first/last 10% {m['cost'][:q].mean():.2f} / "
            f"{m['cost'][-q:].mean():.2f}, expl.var last {m['explained_variance'][-1]:.2f}, "
            f"log_std {np.round(np.asarray(state.params['params']['log_std']), 2)}"
        )


if __name__ == "__main__":
    main()
