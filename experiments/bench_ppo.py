"""Speed of the PPO trainer and the environment on this machine (model §4).

    python -m experiments.bench_ppo [--quick] [--network three_path|mlp]

Prints one table:
  (a) the paper setting (1 env × 2048 steps × 195 updates, 10 epochs, minibatch 256),
      compile time apart (target: ≤ 32 s in all);
  (b) a throughput setting (1024 envs × 16 steps, 10 epochs, minibatch 4096), for
      both networks (target: ≥ 45,000 env-steps/s with the paper's three-path network);
  (c) environment only: random actions, 4096 auto-reset envs (target: ≥ 2e6 env-steps/s);
  (d) 8 seeds of (a) at once with `train_many` against one seed, per update
      (target: ≤ 4.5× one seed's time).
Where the time goes, and the floor of each: `experiments/profile_floor.py`.
Times are wall-clock seconds of the compiled program (best of `--repeats`); CPU time
is shown beside them, since other processes on a shared machine inflate wall time.
`--quick` runs fewer updates (rates are per step, so they stay comparable).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from collections.abc import Callable, Sequence

import jax

from experiments import setup
from sc3jax import Scenario, agents, env, paper_scenario, wrappers
from sc3jax.agents import ppo


def time_jit(fn: Callable, *args, repeats: int = 1) -> tuple[float, float, float, float]:
    """(compile wall, compile cpu, best run wall, its cpu) of jit(fn)(*args)."""
    w, c = time.perf_counter(), time.process_time()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_wall, compile_cpu = time.perf_counter() - w, time.process_time() - c
    best = (float("inf"), 0.0)
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(compiled(*args))
        best = min(best, (time.perf_counter() - w, time.process_time() - c))
    return compile_wall, compile_cpu, *best


def _time_call(call: Callable[[], object], repeats: int = 1) -> tuple[float, ...]:
    """As `time_jit` for an already-jitted call: compile = first call − best later call."""
    w, c = time.perf_counter(), time.process_time()
    jax.block_until_ready(call())
    first = (time.perf_counter() - w, time.process_time() - c)
    best = (float("inf"), 0.0)
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(call())
        best = min(best, (time.perf_counter() - w, time.process_time() - c))
    return first[0] - best[0], first[1] - best[1], *best


def env_rollout(num_envs: int, num_steps: int, scenario: Scenario) -> Callable:
    K = scenario.num_sensors
    step = wrappers.vmapped_agent_step("allocation")

    def run(key: jax.Array) -> jax.Array:
        k_reset, k_act, k_env = jax.random.split(key, 3)
        state, _ = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(k_reset, num_envs), scenario
        )
        actions = jax.random.uniform(k_act, (num_steps, num_envs, K), minval=-1.0, maxval=1.0)
        keys = jax.random.split(k_env, num_steps * num_envs).reshape(num_steps, num_envs)

        def body(state, x):
            a, k = x
            state, _, reward, _, _ = step(k, state, a, scenario)
            return state, reward.mean()

        return jax.lax.scan(body, state, (actions, keys))[1]

    return run


def main(argv: Sequence[str] | None = None) -> None:
    setup.configure_cpu(sharded=False)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer updates")
    p.add_argument("--network", default="three_path", choices=("three_path", "mlp"))
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--only", default="abcd", help="cases to run, e.g. 'ad'")
    args = p.parse_args(argv)
    quick = args.quick
    scenario = paper_scenario()
    key = jax.random.key(0)
    rows: list[tuple[str, str, float, float, float, float, str]] = []

    def add(name, desc, compile_wall, compile_cpu, run_wall, run_cpu, steps, target) -> None:
        rate = steps / run_wall
        rows.append((name, desc, compile_wall, compile_cpu, run_wall, run_cpu, rate, target))
        print(f"  done {name}: compile {compile_wall:.1f}s run {run_wall:.2f}s", flush=True)

    # (a) paper setting
    paper = ppo.PPOConfig(network=args.network)
    if quick:
        paper = dataclasses.replace(paper, total_steps=20 * paper.batch_size)
    if "a" in args.only:
        t = time_jit(ppo.make_train(paper), key, scenario, repeats=args.repeats)
        total = t[0] + t[2] * (195 / paper.num_updates)
        add(
            "(a) paper", f"1x2048 x{paper.num_updates} upd, 10 ep, mb 256, {args.network}",
            *t, paper.num_updates * paper.batch_size,
            f"total {total:.1f}s (195 upd) <= 32s",
        )  # fmt: skip

    # (b) throughput setting, both networks
    for net in ("three_path", "mlp") if "b" in args.only else ():
        cfg = ppo.PPOConfig(
            total_steps=(5 if quick else 20) * 1024 * 16, num_envs=1024, num_steps=16,
            minibatch_size=4096, epochs=10, network=net,
        )  # fmt: skip
        t = time_jit(ppo.make_train(cfg), key, scenario, repeats=args.repeats)
        add(
            "(b) throughput", f"1024x16 x{cfg.num_updates} upd, 10 ep, mb 4096, {net}",
            *t, cfg.num_updates * cfg.batch_size, ">= 45,000/s" if net == "three_path" else "",
        )  # fmt: skip

    # (c) environment only
    T = 64 if quick else 256
    if "c" in args.only:
        t = time_jit(env_rollout(4096, T, scenario), key, repeats=max(args.repeats, 2))
        add("(c) env only", f"4096 envs x {T} steps, random actions", *t, 4096 * T, ">= 2e6/s")

    # (d) 8 seeds at once vs one
    if "d" in args.only:
        cfg = dataclasses.replace(paper, total_steps=(5 if quick else 20) * paper.batch_size)
        one = time_jit(ppo.make_train(cfg), key, scenario, repeats=args.repeats)
        keys = jax.random.split(key, 8)
        many = _time_call(lambda: agents.train_many(keys, scenario, cfg), repeats=args.repeats)
        add("(d) 1 seed", f"as (a), x{cfg.num_updates} upd", *one, cfg.num_updates * 2048, "")
        add(
            "(d) 8 seeds", f"train_many, 8 keys, x{cfg.num_updates} upd", *many,
            8 * cfg.num_updates * 2048, f"{many[2] / one[2]:.2f}x one seed <= 4.5x",
        )  # fmt: skip

    print()
    flags = os.environ.get("XLA_FLAGS", "")
    print(f"device: {jax.devices()[0].device_kind}, {os.cpu_count()} CPUs; "
          f"XLA_FLAGS={flags!r}; load avg {os.getloadavg()[0]:.1f}")  # fmt: skip
    head = ("case", "setting", "compile s (cpu)", "run s (cpu)", "env-steps/s", "target / result")
    print(f"{head[0]:<15} {head[1]:<44} {head[2]:>16} {head[3]:>14} {head[4]:>12}  {head[5]}")
    for name, desc, cw, cc, rw, rc, rate, target in rows:
        print(
            f"{name:<15} {desc:<44} {cw:7.1f} ({cc:5.1f})  {rw:6.2f} ({rc:5.1f}) "
            f"{rate:12,.0f}  {target}"
        )


if __name__ == "__main__":
    main()
