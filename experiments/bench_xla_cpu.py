"""XLA:CPU with and without YNNPACK fusions: speed and memory of a K = 10 figure chunk.

    .venv/bin/python -m experiments.bench_xla_cpu [--system k10] [--points 75 100]
        [--seeds 3] [--episodes 16] [--variant JSON] [--calls 2] [--out DIR]

`sc3jax.configure_cpu` turns XLA:CPU's YNNPACK fusions off (`configure.YNN_OFF`). This
measures why, side by side in one run: each setting in a fresh interpreter (XLA reads
its flags once), the same program, one after the other. The program is a chunk of the
K = 10 figure (`run_sweep` with its `drl_runner` hook): one point per host device (2
devices), `--seeds` agents of the preset `sc3jax train` picks there (mpc_residual_floor,
mpc planning in every cycle) with `--variant`'s fields (default: 2 gradient steps),
trained and evaluated on `--episodes` episodes in one sharded program.

Each interpreter runs the chunk `--calls` times: the first call compiles, later ones find
the compiled program in JAX's cache (measured: 33-57 % less time). Printed and written
(bench_xla_cpu.json in DIR, default runs/bench_xla_cpu): per setting the seconds of each
call and the resident memory after each (its growth from call to call is memory that the
runs did not give back), and the largest relative difference of the points' mean costs
between the settings (float32 rounding of differently fused operations).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from experiments import setup
from experiments.apg_ablation import parse_variant
from sc3jax.configure import CPU_FLAGS, YNN_OFF
from sc3jax.loop.scenario import SYSTEMS, paper_scenario

NAME = "bench_xla_cpu"
#: The figure's K = 10 preset, 2 gradient steps of 32 environments x 16 cycles.
DEFAULT_VARIANT = '{"total_steps": 1024}'
DEVICES = 2
#: XLA_FLAGS of each setting, whole: configure_cpu's other flags and the devices (the
#: child does not call configure_cpu, which would add YNN_OFF to the first).
_COMMON = (
    *(flag for flag in CPU_FLAGS if flag != YNN_OFF),
    f"--xla_force_host_platform_device_count={DEVICES}",
)
SETTINGS = {"ynn_fusions_on": _COMMON, "ynn_fusions_off": (*_COMMON, YNN_OFF)}


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument("--system", default="k10", choices=SYSTEMS)
        p.add_argument("--variant", default=DEFAULT_VARIANT, metavar="JSON",
                       help="APGConfig fields over the system's default preset")  # fmt: skip
        p.add_argument("--points", type=float, nargs="+", default=[75.0, 100.0], metavar="KHZ",
                       help="B_max of the chunk's points, one per device")  # fmt: skip
        p.add_argument("--seeds", type=int, default=3, help="agents per point (vmapped)")
        p.add_argument("--episodes", type=int, default=16, help="evaluation episodes per point")
        p.add_argument("--calls", type=int, default=2, help="calls per setting")
        p.add_argument("--child", choices=sorted(SETTINGS), help=argparse.SUPPRESS)

    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    for b_max in args.points:
        try:  # > 0, finite and representable in float32, as the scenario checks it
            paper_scenario(system=args.system, B_max=b_max * 1e3)
        except ValueError as err:
            setup.usage_error(NAME, f"--points: {err}")
    for flag, value in (("--seeds", args.seeds), ("--episodes", args.episodes),
                        ("--calls", args.calls)):  # fmt: skip
        if value < 1:
            setup.usage_error(NAME, f"{flag}: must be an integer >= 1, got {value}")
    args.fields, _ = parse_variant(args.variant, script=NAME)  # checked fields, else exit 2
    return args


def _resident_gb() -> float:
    """This process's resident memory now (Linux /proc), in GB."""
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e9


def _child(args: argparse.Namespace) -> dict[str, Any]:
    """One setting: the timed calls in this interpreter (XLA_FLAGS set whole by the parent)."""
    import tempfile

    from sc3jax import agents
    from sc3jax.evaluation.sweep import Grid, drl_runner, run_sweep

    scenario = paper_scenario(system=args.system, B_max=args.points[0] * 1e3)
    preset = agents.apg.measured_best_preset(scenario)
    config = agents.make_config("apg", preset, **args.fields)
    grid = Grid(axes={"B_max": tuple(b * 1e3 for b in args.points)}, system=args.system)
    trainer = drl_runner(config, seeds=args.seeds, episodes=args.episodes, name="apg")
    seconds, resident, rows = [], [], []
    for _ in range(args.calls):
        with tempfile.TemporaryDirectory() as scratch, setup.Timer() as timer:
            rows = run_sweep(grid, ["apg"], scratch, seed=args.seed, episodes=args.episodes,
                             chunk_size=len(args.points), progress=False, drl=trainer)  # fmt: skip
        seconds.append(timer.seconds)
        resident.append(_resident_gb())
    costs = [row["cost_mean"] for row in rows]
    return {"seconds": seconds, "resident_gb": resident, "xla_flags": os.environ["XLA_FLAGS"],
            "cost_mean": costs}  # fmt: skip


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parse(argv)
    if args.child is not None:
        print(json.dumps(_child(args)), flush=True)
        return {}
    clock = setup.RunClock()
    out = setup.out_dir(args, NAME)
    results = {name: setup.run_fresh(NAME, [*argv, "--child", name],
                                     env={**os.environ, "XLA_FLAGS": " ".join(flags)})
               for name, flags in SETTINGS.items()}  # fmt: skip
    on, off = results["ynn_fusions_on"], results["ynn_fusions_off"]
    costs_on, costs_off = np.asarray(on["cost_mean"]), np.asarray(off["cost_mean"])
    gap = float(np.max(np.abs(costs_on - costs_off) / np.maximum(np.abs(costs_on), 1e-30)))
    for name, result in results.items():
        result["mean_call_s"] = float(np.mean(result["seconds"]))
        print(f"{name}: calls {', '.join(f'{t:.1f}' for t in result['seconds'])} s "
              f"(compilation included), resident "
              f"{', '.join(f'{g:.2f}' for g in result['resident_gb'])} GB after each")  # fmt: skip
    speedup = on["mean_call_s"] / off["mean_call_s"]
    print(f"without the fusions a call runs {speedup:.2f}x as fast; mean costs apart by at "
          f"most {gap:.1e}")  # fmt: skip
    payload = {"system": args.system, "variant": args.fields,
               "points_khz": args.points, "seeds": args.seeds, "episodes": args.episodes,
               "devices": DEVICES, "results": results, "speedup": speedup,
               "max_relative_gap": gap,
               "run": clock.info(False, {"variant": args.fields, "calls": args.calls})}  # fmt: skip
    setup.write_json(setup.output_paths(out, NAME)["json"], payload)
    return payload


if __name__ == "__main__":
    main()
