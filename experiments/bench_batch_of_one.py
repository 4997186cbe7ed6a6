"""A batch of one: `agents.train_many`'s per-device blocks against a plain `jax.vmap` (model §7).

    .venv/bin/python -m experiments.bench_batch_of_one [--system k10] [--b-max 75]
        [--variant JSON] [--out DIR]

XLA:CPU runs the loops of a vmapped program far slower when a batch axis has length 1,
which is what each device gets when n agents are spread over n devices. `train_many`
therefore maps each device's block itself (`devices.map_blocks`: a block of one runs
unbatched). Measured side by side in one interpreter with one CPU device per core (at
least 2), on the APG agent (preset best with `--variant`'s fields; default: one DAgger
step with the mpc teacher and a small budget) at `--b-max` kHz on `--system`:

  - one agent per device: `train_many` of as many keys as devices against
    `jax.jit(jax.vmap(train))` on the same placed inputs (the program before the blocks);
  - one agent on one device: `agents.train` (what `train_many` of one key runs there)
    against `jax.jit(jax.vmap(train))` of a batch of one.

Each program is compiled first and timed on its second call. Printed and written
(bench_batch_of_one.json in DIR, default runs/bench_batch_of_one): the seconds, their
ratio, and the largest relative difference of the recorded expected costs (the same
computation batched differently: float32 rounding, which a long training amplifies).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from experiments import setup
from experiments.apg_ablation import one_point_grid, parse_variant
from sc3jax.loop.scenario import SYSTEMS

NAME = "bench_batch_of_one"
#: One DAgger step of 64 mpc labels and a few gradient steps: seconds, not minutes.
DEFAULT_VARIANT = '{"distill_steps": 1, "total_steps": 256, "num_envs": 8}'


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument("--system", default="k10", choices=SYSTEMS)
        p.add_argument("--b-max", type=float, default=75.0, metavar="KHZ")
        p.add_argument("--variant", default=DEFAULT_VARIANT, metavar="JSON",
                       help="APGConfig fields over preset best")  # fmt: skip

    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    one_point_grid(args.system, args.b_max, NAME)
    args.fields, args.config = parse_variant(args.variant, script=NAME)
    return args


def _second_call(fn: Callable[[], Any]) -> tuple[float, Any]:
    """(seconds of the second call, its result): the first compiles."""
    import jax

    jax.block_until_ready(fn())
    with setup.Timer() as timer:
        out = jax.block_until_ready(fn())
    return timer.seconds, out


def _gap(a: Any, b: Any) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-30)))


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = _parse(argv)
    import sc3jax

    sc3jax.configure_cpu(devices=max(2, setup.host_devices()))  # before JAX computes
    import jax

    from sc3jax import agents, devices, paper_scenario
    from sc3jax.agents.core import broadcast_scenarios

    clock = setup.RunClock()
    out = setup.out_dir(args, NAME)
    config = args.config
    scenario = paper_scenario(system=args.system, B_max=args.b_max * 1e3)
    train = agents.spec_of(config).make_train(config)
    vmapped = jax.jit(jax.vmap(train))
    mesh = devices.batch_mesh()
    keys = jax.random.split(jax.random.key(args.seed), mesh.size)
    placed = devices.spread((keys, broadcast_scenarios(scenario, mesh.size)), mesh)
    one_scenario = broadcast_scenarios(scenario, 1)
    cases = {  # (the plain vmap, the blocks)
        "one_per_device": (lambda: vmapped(*placed),
                           lambda: agents.train_many(keys, scenario, config)),
        "one_on_one_device": (lambda: vmapped(keys[:1], one_scenario),
                              lambda: agents.train(keys[0], scenario, config)),
    }  # fmt: skip
    results = {}
    for case, (plain, blocks) in cases.items():
        plain_s, (_, plain_metrics) = _second_call(plain)
        blocks_s, (_, blocks_metrics) = _second_call(blocks)
        gap = _gap(np.reshape(plain_metrics["expected_cost"], -1),
                   np.reshape(blocks_metrics["expected_cost"], -1))  # fmt: skip
        results[case] = {"vmap_s": plain_s, "blocks_s": blocks_s, "speedup": plain_s / blocks_s,
                         "max_relative_gap": gap}  # fmt: skip
        print(f"{case.replace('_', ' ')} ({mesh.size} devices, {args.system}, "
              f"{args.b_max:g} kHz): vmap {plain_s:.2f} s, blocks {blocks_s:.2f} s, "
              f"speed-up {plain_s / blocks_s:.1f}x, expected costs apart by at most "
              f"{gap:.1e}")  # fmt: skip
    payload = {"system": args.system, "B_max": args.b_max * 1e3, "variant": args.fields,
               "devices": mesh.size, "results": results,
               "run": clock.info(False, {"variant": args.fields})}  # fmt: skip
    setup.write_json(setup.output_paths(out, NAME)["json"], payload)
    return payload


if __name__ == "__main__":
    main()
