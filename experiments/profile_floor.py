"""Where the PPO trainer's time goes on this CPU, and the floor it could reach (model §4).

    python -m experiments.profile_floor [--quick] [--out DIR]

Measures, in one run on the CPU configuration of the trainers (`configure_cpu`):

  (1) peak: float32 matmul GFLOP/s of XLA on this machine, one large product (the most
      one op gets) and two independent ones in one program (both cores), and at the
      network's own layer shapes (a minibatch of 256 and of 4096 rows × 64);
  (2) the gradient work of one PPO minibatch step (loss, backward pass, Adam) for the
      paper's three-path network and the MLP, at minibatch 256 (paper setting) and 4096
      (throughput setting): time, XLA's FLOP count (`cost_analysis`), achieved GFLOP/s;
  (3) one whole update of each setting against its parts: the rollout (environment and
      policy forward, `collect_rollout`) and epochs × minibatches gradient steps;
  (4) the environment step at 4096 environments, split: the random draws alone, the
      rate-to-precision chain, the Kalman update and prediction, the whole step, and
      the step with auto-reset;

and from these the floor of each of bench_ppo's targets: the gradient FLOPs at the
measured peak plus the rollout at its measured rate. Writes `profile_floor.json` to
`--out` (default runs/profile_floor) and prints the tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import optax

from experiments import setup
from experiments.bench_ppo import time_jit
from sc3jax import Scenario, env, files, paper_scenario, wrappers
from sc3jax.agents import ppo
from sc3jax.agents.ppo import losses, train
from sc3jax.loop import control

Array = jax.Array


def _compile(fn: Callable, *args: Any) -> Any:
    return jax.jit(fn).lower(*args).compile()


def _flops(compiled: Any) -> float:
    """XLA's FLOP count of a compiled program (loops counted once per body: call it on
    loop-free programs)."""
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list):  # older jaxlibs: one dict per computation
        analysis = analysis[0]
    return float(analysis.get("flops", float("nan")))


def matmul_peak(repeats: int) -> dict[str, float]:
    """GFLOP/s of float32 matmuls: large single, two concurrent, and the layer shapes."""
    out: dict[str, float] = {}
    key = jax.random.key(0)
    big = jax.random.normal(key, (1536, 1536), jnp.float32)
    *_, seconds, cpu = time_jit(lambda a: a @ a, big, repeats=repeats)
    cores = cpu / seconds
    out["one 1536^3 product"] = 2 * 1536**3 / seconds / 1e9
    out["cores used by one product"] = cores
    pair = time_jit(lambda a, b: (a @ a, b @ b), big, big + 1.0, repeats=repeats)[2]
    out["two 1536^3 products at once"] = 2 * 2 * 1536**3 / pair / 1e9
    for rows in (256, 4096):
        x = jax.random.normal(key, (rows, 64), jnp.float32)
        w = jax.random.normal(key, (64, 64), jnp.float32)
        # 16 chained layers in one program, so that dispatch does not dominate
        chain = lambda x, w: jax.lax.fori_loop(0, 16, lambda _, h: h @ w, x)  # noqa: E731
        seconds = time_jit(chain, x, w, repeats=repeats)[2]
        out[f"{rows}x64 @ 64x64 layer"] = 16 * 2 * rows * 64 * 64 / seconds / 1e9
    return out


def _batch(config: ppo.PPOConfig, scenario: Scenario) -> tuple[Any, losses.Batch]:
    """A train state and one minibatch of real rollout data for `config`."""
    state = train.init_state(jax.random.key(1), scenario, config)
    state, traj = jax.jit(
        lambda st: train.collect_rollout(jax.random.key(2), st, scenario, config)
    )(state)
    flat = jax.tree.map(
        lambda x: x.reshape((-1,) + x.shape[2:])[: config.minibatch_size],
        losses.Batch(traj.obs, traj.action, traj.log_prob, traj.reward, traj.reward),
    )
    return state, flat


def gradient_step(
    config: ppo.PPOConfig, scenario: Scenario, repeats: int, seeds: int = 1
) -> dict[str, float]:
    """One minibatch step (loss, gradient, Adam), of `seeds` agents vmapped as `train_many`
    does: its FLOPs (XLA's count of the loop-free step) and its time, measured as the
    update's epochs × minibatches steps in one compiled scan (a separate call per step
    would time the dispatch too)."""
    state, batch = _batch(config, scenario)
    tx = losses.make_optimizer(config)
    K = scenario.num_sensors
    count = config.epochs * config.num_minibatches

    def one(carry, batch):
        params, opt_state = carry
        grads, _ = jax.grad(losses.ppo_loss, has_aux=True)(params, batch, config, K)
        updates, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state)

    step = jax.vmap(one) if seeds > 1 else one

    def steps(carry, batch):
        return jax.lax.scan(lambda c, _: (step(c, batch), None), carry, None, length=count)[0]

    carry = (state.params, state.opt_state)
    if seeds > 1:
        carry, batch = jax.tree.map(lambda x: jnp.stack([x] * seeds), (carry, batch))
    flops = _flops(_compile(step, carry, batch))
    seconds = time_jit(steps, carry, batch, repeats=repeats)[2] / count
    return {"seconds": seconds, "flops": flops, "gflops_per_s": flops / seconds / 1e9}


def update_parts(config: ppo.PPOConfig, scenario: Scenario, repeats: int) -> dict[str, float]:
    """Seconds of one whole update and of its rollout alone (compiled programs)."""
    state = train.init_state(jax.random.key(1), scenario, config)

    def rollout(st):
        return train.collect_rollout(jax.random.key(2), st, scenario, config)

    def update(st):
        return train.update_step(st, scenario, config)

    return {
        "rollout_seconds": time_jit(rollout, state, repeats=repeats)[2],
        "update_seconds": time_jit(update, state, repeats=repeats)[2],
    }


def env_parts(num_envs: int, num_steps: int, scenario: Scenario, repeats: int) -> dict[str, float]:
    """Nanoseconds per env-step of each part of the environment step: scans of `num_steps`
    cycles over `num_envs` environments with fixed random allocations; each part carries
    its result into the next cycle's state, so that no work is dropped."""
    s = scenario
    K, n = s.num_sensors, s.num_states
    states, _ = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(jax.random.key(3), num_envs), s
    )
    B = jax.random.dirichlet(jax.random.key(4), jnp.ones(K), (num_envs,)) * s.B_max
    pi = jax.vmap(lambda b, st: env.link_precision(b, st, s)[1])(B, states)
    actions = B / s.B_max * 2 - 1
    step = wrappers.agent_step("allocation", auto_reset=False)
    step_reset = wrappers.vmapped_agent_step("allocation")  # over the batch: the trainers'

    def trace(st: env.EnvState, value: Array) -> env.EnvState:  # keep `value` alive
        return st.replace(h2=st.h2 * (1.0 + 1e-9 * jnp.tanh(jnp.sum(value))))

    def draws(key: Array, st: env.EnvState, b: Array, p: Array, a: Array) -> env.EnvState:
        k_step, k_reset = jax.random.split(key)  # the splits and draws of an auto-reset step
        k_meas, k_proc, k_chan = jax.random.split(k_step, 3)
        k_x, k_h = jax.random.split(k_reset)
        values = [
            jax.random.normal(k_meas, (K,)), jax.random.normal(k_proc, (n,)),
            jax.random.exponential(k_chan, (K,)), jax.random.normal(k_x, (n,)),
            jax.random.exponential(k_h, (K,)),
        ]  # fmt: skip
        return trace(st, jnp.concatenate(values))

    def rates(key: Array, st: env.EnvState, b: Array, p: Array, a: Array) -> env.EnvState:
        return trace(st, env.link_precision(b, st, s)[1])

    def kalman(key: Array, st: env.EnvState, b: Array, p: Array, a: Array) -> env.EnvState:
        x_post, P_post = control.kalman_update(st.xhat, st.P, s.C, p, st.h2)
        xhat, P = control.kalman_predict(x_post, P_post, -s.G @ x_post, s.Phi, s.Gamma, s.V)
        return st.replace(xhat=xhat, P=P)

    def whole(key: Array, st: env.EnvState, b: Array, p: Array, a: Array) -> env.EnvState:
        return step(key, st, a, s)[0]

    def with_reset(keys: Array, st: env.EnvState, b: Array, p: Array, a: Array) -> env.EnvState:
        return step_reset(keys, st, a, s)[0]

    parts = {
        "random draws": jax.vmap(draws),
        "rate to precision": jax.vmap(rates),
        "Kalman update + predict": jax.vmap(kalman),
        "whole step": jax.vmap(whole),
        "step + auto-reset": with_reset,
    }
    out = {}
    key = jax.random.key(5)
    for name, batched in parts.items():

        def run(key: Array, states: env.EnvState, batched=batched) -> env.EnvState:
            keys = jax.random.split(key, (num_steps, num_envs))
            cycle = lambda st, k: (batched(k, st, B, pi, actions), None)  # noqa: E731
            return jax.lax.scan(cycle, states, keys)[0]

        seconds = time_jit(run, key, states, repeats=repeats)[2]
        out[name] = seconds / (num_steps * num_envs) * 1e9
    return out


def floors(
    report: dict[str, Any], settings: dict[str, ppo.PPOConfig]
) -> dict[str, dict[str, float]]:
    """Each bench_ppo target against its floor: gradient FLOPs at the measured peak (one
    product, the most a single op got) plus the rollout at its measured time."""
    peak = report["peak_gflops"]["one 1536^3 product"] * 1e9
    out = {}
    for name, part in report["settings"].items():
        config = settings[name]
        steps = config.epochs * config.num_minibatches
        grad_floor = steps * part["gradient"]["flops"] / peak
        floor = part["rollout_seconds"] + grad_floor
        out[name] = {
            "measured_update_s": part["update_seconds"],
            "rollout_s": part["rollout_seconds"],
            "gradient_s": steps * part["gradient"]["seconds"],
            "gradient_at_peak_s": grad_floor,
            "floor_update_s": floor,
            "measured_env_steps_per_s": config.batch_size / part["update_seconds"],
            "floor_env_steps_per_s": config.batch_size / floor,
        }
    return out


def _settings(quick: bool) -> dict[str, ppo.PPOConfig]:
    """bench_ppo's paper (a) and throughput (b) settings, for both networks."""
    paper = ppo.PPOConfig()
    throughput = ppo.PPOConfig(num_envs=1024, num_steps=16, minibatch_size=4096, epochs=10)
    nets = ("three_path",) if quick else ("three_path", "mlp")
    return {
        f"{name} {net}": dataclasses.replace(config, network=net)
        for net in nets
        for name, config in (("paper", paper), ("throughput", throughput))
    }


def main(argv: Sequence[str] | None = None) -> None:
    setup.configure_cpu(sharded=False)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats and cases (smoke run)")
    p.add_argument("--out", default=None, help="output directory (default runs/profile_floor)")
    args = p.parse_args(argv)
    repeats = 2 if args.quick else 5
    scenario = paper_scenario()
    settings = _settings(args.quick)
    report: dict[str, Any] = {"peak_gflops": matmul_peak(repeats), "settings": {}}
    for name, config in settings.items():
        part = update_parts(config, scenario, repeats)
        part["gradient"] = gradient_step(config, scenario, repeats)
        if name.startswith("paper"):  # bench_ppo (d): 8 seeds at once
            part["gradient_8_seeds"] = gradient_step(config, scenario, repeats, seeds=8)
        report["settings"][name] = part
        print(f"  done {name}", flush=True)
    envs, steps = (512, 16) if args.quick else (4096, 64)
    report["env_setting"] = {"envs": envs, "steps": steps}
    report["env_ns_per_step"] = env_parts(envs, steps, scenario, repeats)
    report["floors"] = floors(report, settings)
    report["machine"] = {
        "cpus": os.cpu_count(),
        "load_avg": os.getloadavg()[0],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    report["versions"] = files.versions()
    _print(report)
    out = Path(args.out or "runs/profile_floor")
    out.mkdir(parents=True, exist_ok=True)
    files.write_atomic(out / "profile_floor.json", json.dumps(report, indent=2))


def _print(report: dict[str, Any]) -> None:
    print("\nfloat32 matmul, GFLOP/s")
    for name, value in report["peak_gflops"].items():
        print(f"  {name:<32} {value:8.1f}")
    print("\ngradient work of one minibatch step (loss, backward, Adam)")
    for name, part in report["settings"].items():
        g = part["gradient"]
        print(f"  {name:<24} {g['seconds'] * 1e3:8.3f} ms  {g['flops'] / 1e6:9.2f} MFLOP  "
              f"{g['gflops_per_s']:7.1f} GFLOP/s")  # fmt: skip
        if "gradient_8_seeds" in part:
            g8 = part["gradient_8_seeds"]
            print(f"  {'  8 seeds vmapped':<24} {g8['seconds'] * 1e3:8.3f} ms  "
                  f"{g8['flops'] / 1e6:9.2f} MFLOP  {g8['gflops_per_s']:7.1f} GFLOP/s  "
                  f"({g8['seconds'] / g['seconds']:.2f}x one seed)")  # fmt: skip
    print("\none update, seconds: measured, its parts, and the floor; env-steps/s")
    head = ("update", "rollout", "gradient", "grad@peak", "floor", "measured/s", "floor/s")
    print(f"  {'setting':<24}" + "".join(f"{h:>11}" for h in head))
    for name, f in report["floors"].items():
        keys = ("measured_update_s", "rollout_s", "gradient_s", "gradient_at_peak_s",
                "floor_update_s")  # fmt: skip
        rates = f"{f['measured_env_steps_per_s']:11,.0f}{f['floor_env_steps_per_s']:11,.0f}"
        print(f"  {name:<24}" + "".join(f"{f[k]:11.4f}" for k in keys) + rates)
    print(f"\nenvironment step at {report['env_setting']['envs']} envs, ns per env-step")
    for name, value in report["env_ns_per_step"].items():
        print(f"  {name:<28} {value:8.1f}")
    print(f"\n{report['machine']}")


if __name__ == "__main__":
    main()
