"""Latency of the hub's online cycle (paper §III-E) on CPU: allocate + update per cycle.

    .venv/bin/python -m experiments.bench_online [--cycles 10000] [--algo apg]
        [--network three_path] [--planner-cycles 200]

Measures, after warm-up, the wall time per cycle of
  - two calls: ``B = alloc.allocate(h2); u = alloc.update(y, B, h2)``;
  - fused: ``u, B_next = alloc.cycle(y, B, h2, h2_next)`` (one compiled call);
  - the deployed actor's allocation alone (``alloc.allocate``);
  - the NumPy-only actor (`sc3jax.deploy.export.numpy_actor`) forward pass alone;
  - side by side, the allocation of the planners `greedy` and `mpc` (model §3.4, §3.8) on
    the same prior: one jitted call of the scheme per cycle (`--planner-cycles` calls).
Inputs are NumPy arrays (as a deployment would pass them), outputs are
converted back to NumPy, so the numbers include dispatch and transfers.
A freshly initialised agent of `--algo` (default apg, the default agent; `--network`
applies to ppo; latency does not depend on training). Measured latencies: README.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Sequence

import jax
import numpy as np

from experiments import setup
from sc3jax import agents, paper_scenario
from sc3jax.agents import networks
from sc3jax.deploy.export import export_actor_npz, numpy_actor, numpy_observation
from sc3jax.deploy.online import OnlineAllocator
from sc3jax.loop.env import EnvState
from sc3jax.schemes import get_scheme

#: The planners timed beside the deployed actor.
PLANNERS = ("greedy", "mpc")


def _time(fn, cycles: int, repeats: int) -> tuple[float, float]:
    """Best of `repeats` mean (wall, process CPU) µs per call over `cycles` calls. CPU time
    is the better figure on a shared machine, where other processes inflate wall time."""
    wall = cpu = float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(cycles):
            fn(i)
        wall = min(wall, (time.perf_counter() - t0) / cycles * 1e6)
        cpu = min(cpu, (time.process_time() - c0) / cycles * 1e6)
    return wall, cpu


def _planner(name: str, scenario, h2s: np.ndarray, xhat: np.ndarray, P: np.ndarray):
    """``fn(i)``: the scheme `name`'s bandwidths for the prior (x̂, P) and channel h2s[i],
    NumPy in and out (compiled and warmed up here)."""
    scheme = jax.jit(get_scheme(name))
    keys = jax.random.split(jax.random.key(1), len(h2s))

    def fn(i: int) -> np.ndarray:
        state = EnvState(x=xhat, xhat=xhat, P=P, h2=h2s[i], t=np.int32(0),
                         unstable_count=np.int32(0), diverged=np.bool_(False))  # fmt: skip
        return np.asarray(scheme(keys[i], state, scenario))

    for i in range(5):
        fn(i)
    return fn


def main(argv: Sequence[str] | None = None) -> None:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")  # a CPU latency, also where a GPU is
    setup.configure_cpu(sharded=False)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--planner-cycles", type=int, default=200)
    ap.add_argument("--algo", default=agents.DEFAULT_AGENT, choices=list(agents.AGENTS))
    ap.add_argument("--network", default="three_path", choices=networks.NETWORKS)
    args = ap.parse_args(argv)

    s = paper_scenario()
    fields = {"network": args.network} if args.algo == "ppo" else {}
    config = agents.make_config(args.algo, **fields)
    K = s.num_sensors
    agent = agents.get_agent(args.algo).init_state(jax.random.key(0), s, config)
    alloc = OnlineAllocator(agent, config, s)
    rng = np.random.default_rng(0)
    h2s = (np.asarray(s.g) * rng.exponential(size=(args.cycles + 1, K))).astype(np.float32)
    ys = rng.standard_normal((args.cycles, K)).astype(np.float32)

    def two_calls(i):
        B = alloc.allocate(h2s[i])
        alloc.update(ys[i], B, h2s[i])

    state = {"B": alloc.allocate(h2s[0])}

    def fused(i):
        _, state["B"] = alloc.cycle(ys[i], state["B"], h2s[i], h2s[i + 1])

    with tempfile.TemporaryDirectory() as tmp:
        act = numpy_actor(export_actor_npz(agent, config, f"{tmp}/actor.npz"))
    xhat, P = alloc.twin
    p, B_max, N0 = np.asarray(s.p), float(s.B_max), float(s.N0)

    def numpy_forward(i):
        act(numpy_observation(h2s[i], xhat, P, p, B_max, N0))

    def actor_allocate(i):
        alloc.allocate(h2s[i])

    for fn in (two_calls, fused, numpy_forward, actor_allocate):  # warm-up: compile, caches
        for i in range(200):
            fn(i)
    alloc.reset()
    print(f"device {jax.devices()[0].device_kind}, agent {args.algo}"
          f"{f' ({args.network})' if args.algo == 'ppo' else ''}, {args.cycles} cycles "
          f"(planners {args.planner_cycles}), best of {args.repeats}")  # fmt: skip
    rows = [
        ("allocate + update (two jitted calls)", two_calls, "cycle", args.cycles),
        ("cycle (one fused jitted call)", fused, "cycle", args.cycles),
        (f"{args.algo} allocate alone (actor)", actor_allocate, "cycle", args.cycles),
        ("NumPy actor forward (observe + act)", numpy_forward, "call", args.cycles),
    ]
    rows += [(f"{name} allocate (one jitted plan)", _planner(name, s, h2s, xhat, P), "cycle",
              args.planner_cycles) for name in PLANNERS]  # fmt: skip
    for label, fn, unit, cycles in rows:
        wall, cpu = _time(fn, cycles, args.repeats)
        print(f"{label:<38} {wall:9.1f} µs/{unit} wall  {cpu:9.1f} µs/{unit} CPU")
    print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
