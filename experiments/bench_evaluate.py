"""One evaluation on one CPU device against the same evaluation split over several (model §7:
`evaluate(..., split_episodes=True)` splits its episodes over the process's devices).

    .venv/bin/python -m experiments.bench_evaluate [--system k10] [--b-max 100]
        [--scheme mpc] [--episodes 64] [--devices 2] [--out DIR]

Each device count runs in its own interpreter (XLA fixes the count when it starts), one
after the other in this run: `evaluation.evaluate_timed` of `--scheme` at `--b-max` kHz on
`--system` with `--episodes` episodes (evaluation key 0), compile and run seconds apart.
Printed and written (bench_evaluate.json in DIR, default runs/bench_evaluate): the run
seconds per device count, their ratio, and how far the per-episode costs of the split run
are from the one-device run's (the same episodes; a planner's shares move by float
rounding, model §7).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

from experiments import setup

NAME = "bench_evaluate"


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument("--system", default="k10", help="paper_scenario's system")
        p.add_argument("--b-max", type=float, default=100.0, metavar="KHZ")
        p.add_argument("--scheme", default="mpc", help="a registered scheme")
        p.add_argument("--episodes", type=int, default=64)
        p.add_argument("--devices", type=int, default=2, help="the split run's device count")
        p.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)

    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    if args.episodes < 2:
        setup.usage_error(NAME, f"--episodes: must be >= 2, got {args.episodes}")
    if args.devices < 2:
        setup.usage_error(NAME, f"--devices: must be >= 2, got {args.devices}")
    if not 0 < args.b_max < float("inf"):
        setup.usage_error(NAME, f"--b-max: must be a finite number of kHz > 0, got {args.b_max}")
    return args


def _worker(args: argparse.Namespace) -> None:
    """In its own interpreter: the timed evaluation on `args.worker` devices, one JSON line."""
    import sc3jax

    sc3jax.configure_cpu(devices=args.worker)
    import jax

    from sc3jax import paper_scenario
    from sc3jax.evaluation import evaluate_timed

    scenario = paper_scenario(system=args.system, B_max=args.b_max * 1e3)
    result, compile_s, run_s = evaluate_timed(scenario, args.scheme, jax.random.key(0),
                                              args.episodes, split_episodes=True)  # fmt: skip
    print(json.dumps({"devices": len(jax.local_devices()), "compile_s": compile_s,
                      "run_s": run_s, "cost_mean": result.cost_mean,
                      "episode_cost": result.episode_cost.tolist()}))  # fmt: skip


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parse(argv)
    if args.worker is not None:
        _worker(args)
        return {}
    clock = setup.RunClock()
    out = setup.out_dir(args, NAME)
    one, split = (
        setup.run_fresh(NAME, [*argv, "--worker", str(count)]) for count in (1, args.devices)
    )
    gaps = [abs(b - a) / abs(a) for a, b in zip(one["episode_cost"], split["episode_cost"],
                                                strict=True)]  # fmt: skip
    payload = {"system": args.system, "B_max": args.b_max * 1e3, "scheme": args.scheme,
               "episodes": args.episodes, "runs": [one, split],
               "speedup": one["run_s"] / split["run_s"], "max_relative_gap": max(gaps),
               "mean_relative_gap": abs(split["cost_mean"] - one["cost_mean"]) / one["cost_mean"],
               "run": clock.info(False, {})}  # fmt: skip
    setup.write_json(setup.output_paths(out, NAME)["json"], payload)
    for run in (one, split):
        print(f"{args.scheme} at {args.b_max:g} kHz ({args.system}), {args.episodes} episodes "
              f"on {run['devices']} device(s): run {run['run_s']:.2f} s, "
              f"compile {run['compile_s']:.1f} s, cost {run['cost_mean']:.6g}")  # fmt: skip
    print(f"speed-up {payload['speedup']:.2f}x; per-episode costs apart by at most "
          f"{payload['max_relative_gap']:.2e} (relative), the means by "
          f"{payload['mean_relative_gap']:.2e}")  # fmt: skip
    return payload


if __name__ == "__main__":
    main()
