"""How the work grows with the number of sensors: time per cycle of every scheme and of the
environment step, against K (model §2, §3).

    .venv/bin/python -m experiments.bench_scale [--quick] [--out DIR] [--envs 64]
        [--sensors 1 2 4 10 16 20 50 100] [--square 2 4 10 20]
        [--schemes equal sensing communication greedy mpc tokens] [--mpc-max 10]
        [--ppo-max 100]

Two families of scenarios (`paper_scenario(num_sensors=K, num_states=n)`):
  - "n=4": K sensors observing the paper's 4-state plant (sensor k reads state k mod 4);
  - "K=n": the random system "k10" resized to n = K states, one sensor per state (its
    greedy costs K n² + n³ per allocation and start: K = n = 50, 100 are left out of the
    default list, at about 1e9 and 1e10 operations per greedy cycle by count).
For each K and scheme: the compile time and the time per env-cycle of the scheme jitted
and vmapped over `--envs` states (best of `--repeats` calls); for the environment, the
time per env-step of `env.step_bandwidth` (equal allocation) at 1 and `--step-envs`
environments, with the compiled program's memory (arguments, outputs and temporaries, by
XLA's memory analysis); "tokens" is the sensor-token actor (model §6.4, untrained: the
same work as a trained one); "ppo" is one PPO update at the throughput setting (1024
envs × 16 steps, 10 epochs of minibatch 4096, the paper's network; up to `--ppo-max`
sensors), per env-step, with its memory. `mpc` runs up to `--mpc-max` sensors (its work
grows with its greedy starts along every sampled path). The fitted growth exponent of
each series (least squares of log time on log K over K ≥ 4) is in the JSON and printed. Writes
bench_scale.{csv,json,png} to DIR (runs/bench_scale).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments import plotting, setup
from sc3jax.files import write_atomic
from sc3jax.loop import env
from sc3jax.loop.scenario import Scenario, paper_scenario
from sc3jax.schemes import registry
from sc3jax.schemes.baselines import equal

NAME = "bench_scale"
SENSORS = (1, 2, 4, 10, 16, 20, 50, 100)
SQUARE = (2, 4, 10, 20)
SCHEMES = ("equal", "sensing", "communication", "greedy", "mpc", "tokens")
#: PPO's throughput setting (experiments/bench_ppo.py (b)): one update per timing.
PPO_THROUGHPUT = {"num_envs": 1024, "num_steps": 16, "minibatch_size": 4096, "epochs": 10}
QUICK = {"sensors": (1, 4, 16), "square": (4, 10), "envs": 8, "step_envs": 64}
#: Smallest K in the fitted growth exponent (below, constant overheads dominate).
FIT_FROM = 4


def _scenario(family: str, size: int) -> Scenario:
    if family == "n=4":
        return paper_scenario(num_sensors=size)
    return paper_scenario(system="k10", num_states=size)


def _states(s: Scenario, envs: int) -> env.EnvState:
    """States after a reset and two equal-allocation cycles, one per environment."""

    def one(key: jax.Array) -> env.EnvState:
        k_reset, k1, k2 = jax.random.split(key, 3)
        state, _ = env.reset(k_reset, s)
        for k in (k1, k2):
            state, *_ = env.step_bandwidth(k, state, equal(k, state, s), s)
        return state

    return jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(0), envs))


def _timed(fn: Callable[[], Any], repeats: int) -> tuple[float, float]:
    """(first call's wall s, including compilation; best later call's wall s)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return first, best


def _compiled(fn: Callable, *args: Any) -> tuple[Any, float, float]:
    """jit(fn) compiled once for `args`: (the executable, compile seconds, MiB of its
    arguments, outputs and temporaries by XLA's memory analysis)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    seconds = time.perf_counter() - t0
    analysis = compiled.memory_analysis()
    used = (analysis.argument_size_in_bytes + analysis.output_size_in_bytes
            + analysis.temp_size_in_bytes)  # fmt: skip
    return compiled, seconds, used / 2**20


def _scheme(name: str, s: Scenario) -> Any:
    """The scheme function of a registered name, or the (untrained) token actor."""
    if name != "tokens":
        return registry.bind(name).scheme
    from sc3jax import agents

    config = agents.make_config("apg", "tokens", num_envs=1, window=1, total_steps=1)
    return agents.as_scheme(agents.get_agent("apg").init_state(jax.random.key(0), s, config),
                            config).scheme  # fmt: skip


def time_scheme(name: str, s: Scenario, states: env.EnvState, repeats: int) -> dict[str, float]:
    """Compile seconds and µs per env-cycle of scheme `name` vmapped over `states`."""
    run = jax.jit(jax.vmap(_scheme(name, s), in_axes=(None, 0, None)))
    key = jax.random.key(1)
    first, best = _timed(lambda: run(key, states, s), repeats)
    envs = states.h2.shape[0]
    return {"compile_s": first - best, "us_per_env_cycle": best / envs * 1e6}


def time_step(s: Scenario, envs: int, repeats: int) -> dict[str, float]:
    """µs per env-step of `env.step_bandwidth` with the equal split, `envs` environments,
    and the step program's memory."""
    states = _states(s, envs)
    B = jnp.full((envs, s.num_sensors), s.B_max / s.num_sensors, s.B_max.dtype)
    keys = jax.random.split(jax.random.key(2), envs)
    fn = jax.vmap(lambda k, x, b: env.step_bandwidth(k, x, b, s)[0])
    step, _, memory = _compiled(fn, keys, states, B)
    return {"us_per_env_cycle": _timed(lambda: step(keys, states, B), repeats)[1] / envs * 1e6,
            "memory_mib": memory}  # fmt: skip


def time_ppo_update(s: Scenario, repeats: int) -> dict[str, float]:
    """µs per env-step of one PPO update at the throughput setting, and its memory."""
    from sc3jax.agents import ppo

    config = ppo.PPOConfig(total_steps=16 * 1024, **PPO_THROUGHPUT)
    state = ppo.init_state(jax.random.key(0), s, config)
    update, compile_s, memory = _compiled(lambda st: ppo.update_step(st, s, config)[1], state)
    best = _timed(lambda: update(state), repeats)[1]
    return {"compile_s": compile_s, "us_per_env_cycle": best / config.batch_size * 1e6,
            "memory_mib": memory}  # fmt: skip


def growth_exponent(sizes: Sequence[int], times: Sequence[float]) -> float | None:
    """Least-squares slope of log time on log K over K ≥ FIT_FROM (None below 2 points)."""
    pts = [(k, t) for k, t in zip(sizes, times, strict=True) if k >= FIT_FROM and t > 0]
    if len(pts) < 2:
        return None
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument("--sensors", type=int, nargs="+", default=None)
        p.add_argument("--square", type=int, nargs="+", default=None)
        p.add_argument("--schemes", nargs="+", default=list(SCHEMES), choices=SCHEMES)
        p.add_argument("--envs", type=int, default=None, help="states per scheme call (64)")
        p.add_argument("--step-envs", type=int, default=None, help="envs of the step (4096)")
        p.add_argument("--mpc-max", type=int, default=10, help="largest K that runs mpc")
        p.add_argument("--ppo-max", type=int, default=100,
                       help="largest K of the PPO update series (n=4 family; 0: none)")  # fmt: skip
        p.add_argument("--repeats", type=int, default=3)

    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    defaults = {"sensors": SENSORS, "square": SQUARE, "envs": 64, "step_envs": 4096}
    for field, value in defaults.items():
        if getattr(args, field) is None:
            setattr(args, field, QUICK[field] if args.quick else value)
    for flag, values in (("--sensors", args.sensors), ("--square", args.square)):
        if any(not 1 <= k <= 1000 for k in values):
            _refuse(f"{flag}: sizes must be in [1, 1000], got {values}")
    for flag, value in (("--envs", args.envs), ("--step-envs", args.step_envs),
                        ("--repeats", args.repeats)):  # fmt: skip
        if not 1 <= value <= 1_000_000:
            _refuse(f"{flag}: must be in [1, 1000000], got {value}")
    if args.ppo_max < 0:
        _refuse(f"--ppo-max: must be >= 0, got {args.ppo_max}")
    return args


def _refuse(message: str) -> None:
    """Bad input: one line on stderr, exit status 2, before anything is computed."""
    print(f"bench_scale: {message}", file=sys.stderr)
    raise SystemExit(2)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu(sharded=False)
    args = _parse(argv)
    clock = setup.RunClock()
    out = setup.out_dir(args, NAME)
    rows: list[dict[str, Any]] = []
    for family, sizes in (("n=4", args.sensors), ("K=n", args.square)):
        for K in sizes:
            s = _scenario(family, K)
            states = _states(s, args.envs)
            base = {"family": family, "sensors": K, "states": s.num_states}
            for envs in (1, args.step_envs):
                rows.append({**base, "series": f"step@{envs}",
                             **time_step(s, envs, args.repeats)})  # fmt: skip
            if family == "n=4" and K <= args.ppo_max:
                rows.append({**base, "series": "ppo", **time_ppo_update(s, args.repeats)})
                print(_line(rows[-1]), flush=True)
            for name in args.schemes:
                if name == "mpc" and K > args.mpc_max:
                    continue
                rows.append({**base, "series": name, **time_scheme(name, s, states, args.repeats)})
                print(_line(rows[-1]), flush=True)
    exponents = {
        f"{family}/{series}": growth_exponent(
            [r["sensors"] for r in sel], [r["us_per_env_cycle"] for r in sel]
        )
        for family in ("n=4", "K=n")
        for series in sorted({r["series"] for r in rows})
        if (sel := [r for r in rows if r["family"] == family and r["series"] == series])
    }
    paths = setup.output_paths(out, NAME)
    write_atomic(paths["csv"], _csv(rows))
    payload = {"rows": rows, "exponents": exponents, "envs": args.envs,
               "step_envs": args.step_envs, "run": clock.info(args.quick, {})}  # fmt: skip
    setup.write_json(paths["json"], payload)
    _figure(rows, paths["png"])
    for series, exponent in exponents.items():
        print(f"growth exponent {series}: {'n/a' if exponent is None else f'{exponent:.2f}'}")
    return payload


def _line(row: dict[str, Any]) -> str:
    memory = f"  {row['memory_mib']:8.1f} MiB" if "memory_mib" in row else ""
    return (f"{row['family']:>4} K={row['sensors']:<4} {row['series']:<14} "
            f"{row['us_per_env_cycle']:10.1f} µs/env-cycle  "
            f"compile {row['compile_s']:6.1f} s{memory}")  # fmt: skip


def _csv(rows: list[dict[str, Any]]) -> str:
    fields = ("family", "sensors", "states", "series", "us_per_env_cycle", "compile_s",
              "memory_mib")  # fmt: skip
    lines = [",".join(fields)]
    for r in rows:
        cells = [r.get(f, "") for f in fields]
        lines.append(",".join(f"{c:.6g}" if isinstance(c, float) else str(c) for c in cells))
    return "\n".join(lines) + "\n"


def _figure(rows: list[dict[str, Any]], path: Any) -> None:
    fig, axes = plotting.new_figure(plotting.TWO_PANELS, ncols=2)
    names = sorted({r["series"] for r in rows})
    colours = {name: f"C{i % 10}" for i, name in enumerate(names)}  # one per series
    for ax, family in zip(axes, ("n=4", "K=n"), strict=True):
        for series in names:
            sel = [r for r in rows if r["family"] == family and r["series"] == series]
            if sel:
                ax.loglog([r["sensors"] for r in sel], [r["us_per_env_cycle"] for r in sel],
                          "o-", label=series, color=colours[series])  # fmt: skip
        ax.set_ylabel("µs per env-cycle")
        ax.set_xlabel("sensors K")
        ax.set_title("K sensors, 4-state plant" if family == "n=4" else "K sensors, K states")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8, ncol=2)
    plotting.save(fig, path)


if __name__ == "__main__":
    main()
