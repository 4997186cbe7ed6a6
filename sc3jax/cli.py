"""Command line: `sc3jax evaluate ...` (and `sc3jax train ...`).

Run `sc3jax <command> --help` for the options.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

#: The non-learning schemes the evaluate command runs by default (SPEC §3).
BASELINES = ("equal", "sensing", "communication", "greedy", "full")


def _scenario(args: argparse.Namespace):
    from sc3jax.scenario import Scenario, paper_scenario

    overrides: dict[str, Any] = {}
    if args.b_max is not None:
        overrides["B_max"] = args.b_max
    if args.scenario:
        scenario = Scenario.from_json(args.scenario)
        if overrides:
            data = {**scenario.to_dict(), **overrides}
            scenario = Scenario.from_dict(data)
        return scenario
    return paper_scenario(scenario_seed=args.scenario_seed, system=args.system, **overrides)


def _write_json(path: str, config: dict, scenario, results: list) -> None:
    payload = {
        "config": config,
        "scenario": scenario.to_dict(),
        "results": {r.scheme: r.to_dict() for r in results},
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(payload, indent=1))


def cmd_evaluate(args: argparse.Namespace) -> int:
    import jax

    from sc3jax.allocation import get_scheme
    from sc3jax.evaluate import evaluate, format_table

    for name in args.schemes:  # fail on unknown names before anything compiles
        get_scheme(name)
    scenario = _scenario(args)
    key = jax.random.PRNGKey(args.seed)
    results, start = [], time.perf_counter()
    for name in args.schemes:
        results.append(evaluate(scenario, name, key, episodes=args.episodes))
    elapsed = time.perf_counter() - start
    title = (
        f"B_max = {float(scenario.B_max) / 1e3:g} kHz, {args.episodes} episodes x "
        f"{scenario.horizon} cycles, seed {args.seed}: mean LQR cost per cycle"
    )
    print(format_table(results, title))
    print(f"evaluated {len(results)} schemes in {elapsed:.1f} s")
    if args.out:
        config = {
            "command": "evaluate",
            "schemes": list(args.schemes),
            "episodes": args.episodes,
            "seed": args.seed,
            "scenario_file": args.scenario,
            "system": args.system,
            "scenario_seed": args.scenario_seed,
        }
        _write_json(args.out, config, scenario, results)
        print(f"wrote {args.out}")
    return 0


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    from sc3jax.scenario import SYSTEMS

    p.add_argument("--scenario", metavar="FILE", help="scenario JSON (default: paper default)")
    p.add_argument("--b-max", type=float, metavar="HZ", help="override the bandwidth budget")
    p.add_argument(
        "--system",
        default="paper",
        choices=SYSTEMS,
        help="built-in system when no --scenario is given",
    )
    p.add_argument(
        "--scenario-seed",
        type=int,
        default=0,
        help="seed of the sensor positions and P1 of the built-in scenario",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sc3jax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    ev = sub.add_parser("evaluate", help="evaluate allocation schemes on common random draws")
    _add_scenario_args(ev)
    ev.add_argument("--schemes", nargs="+", default=list(BASELINES), metavar="NAME")
    ev.add_argument("--episodes", type=int, default=1000)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--out", metavar="FILE.json", help="write results with config and scenario")
    ev.set_defaults(func=cmd_evaluate)
    return parser


def main(argv: list[str] | None = None) -> int:
    # Before JAX starts (it is imported lazily): single-threaded Eigen is several times
    # faster for the loop's tiny batched matrix products on CPU; a user's flag wins.
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as err:  # bad input: a clear message, no traceback
        print(f"sc3jax: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
