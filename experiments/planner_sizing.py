"""Sizing of the planners: `mpc` cost vs horizon H and sampled paths S, its time per cycle,
and the `prescient` bound's gap by restarts (model §3.8, §3.9).

    python -m experiments.planner_sizing [--quick] [--out DIR] [--seed 0] [--episodes N]
        [--system paper] [--b-max HZ] [--versus greedy] [--specs mpc:H=5,S=16 ...]

On the --system scenario (paper) at --b-max (50 kHz), every configuration is evaluated on
the same draws (key --seed) as the --versus scheme (greedy); the table gives the cost,
its paired difference to that scheme (95% CI) and the run time per cycle (all episodes
vmapped on one device, compilation excluded). E.g. whether a stronger planner beats mpc
at K = 10 (how much a causal scheme can still gain there): `--system k10 --b-max 75e3
--versus mpc --specs mpc:H=4,S=8,iters=20`. Writes planner_sizing.{csv,json} to DIR
(runs/planner_sizing).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

from experiments import setup
from sc3jax.evaluation.sweep import write_csv

NAME = "planner_sizing"
HORIZONS = (1, 2, 3, 5)
PATHS = (1, 4, 16)
#: The bound's restarts: the default, then more descent steps and every candidate descending.
PRESCIENT_SPECS = ("prescient", "prescient:iters=200", "prescient:iters=200,descents=1024")


def specs(quick: bool) -> list[str]:
    """Scheme specs in table order: greedy, mpc over H × S (H = 1 once), prescient variants."""
    if quick:
        return ["greedy", "mpc:H=1", "mpc:H=2,S=2", "prescient:iters=20"]
    mpc = ["mpc:H=1"] + [f"mpc:H={h},S={s}" for h in HORIZONS[1:] for s in PATHS]
    return ["greedy", *mpc, *PRESCIENT_SPECS]


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu(sharded=False)
    import jax

    from sc3jax.evaluation import evaluate_timed, paired_difference

    args = _parse(argv)
    scenario = args.scenario
    key = jax.random.PRNGKey(args.seed)
    out = setup.out_dir(args, NAME)
    clock = setup.RunClock()
    rows, reference = [], None
    chosen = specs(args.quick) if args.specs is None else args.specs
    for spec in dict.fromkeys([args.versus, *chosen]):
        result, compile_s, run_s = evaluate_timed(scenario, spec, key, args.episodes)
        reference = reference or result
        diff = paired_difference(result, reference)
        rows.append({
            "scheme": spec, "cost": result.cost_mean, "cost_ci95": result.cost_ci95,
            "expected_cost": result.expected_cost, "diverged": result.diverged,
            "versus": args.versus, "diff_mean": diff.diff_mean, "diff_ci95": diff.diff_ci95,
            "verdict": diff.verdict, "compile_s": compile_s, "run_s": run_s,
            "us_per_cycle": 1e6 * run_s / (args.episodes * scenario.horizon),
        })  # fmt: skip
        print(_line(rows[-1]), flush=True)
    paths = setup.output_paths(out, NAME)
    write_csv(rows, paths["csv"])
    budget = {"episodes": args.episodes, "system": args.system, "B_max": args.b_max,
              "versus": args.versus}  # fmt: skip
    setup.write_json(paths["json"], {**clock.info(args.quick, budget), "rows": rows})
    return {"rows": rows}


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    """The flags, each checked before anything compiles (a bad one: usage error, exit 2)."""
    from sc3jax.loop.scenario import SYSTEMS
    from sc3jax.schemes.registry import get_scheme

    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument("--episodes", type=int, default=None, help="default 500 (--quick 8)")
        p.add_argument("--system", default="paper", choices=SYSTEMS)
        p.add_argument("--b-max", type=float, default=50e3, help="bandwidth budget in Hz")
        p.add_argument(
            "--versus",
            default="greedy",
            metavar="SCHEME",
            help="the reference of the paired differences (evaluated first)",
        )
        p.add_argument("--specs", nargs="+", default=None,
                       help="only these specs (the --versus scheme is added)")  # fmt: skip

    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    if args.episodes is None:
        args.episodes = 8 if args.quick else 500
    if args.episodes < 2:
        setup.usage_error(NAME, f"--episodes: must be >= 2 (a CI needs two), got {args.episodes}")
    for spec in [args.versus, *(args.specs or [])]:
        try:
            get_scheme(spec)
        except ValueError as err:
            flag = "--versus" if spec == args.versus else "--specs"
            setup.usage_error(NAME, f"{flag}: {err}")
    args.scenario = _scenario(args)  # a bad budget: usage error before anything compiles
    return args


def _scenario(args: argparse.Namespace):
    """The --system scenario at --b-max Hz (checked as a sweep's axis is: a bad budget is a
    usage error)."""
    from experiments.apg_ablation import one_point_grid, one_point_scenario

    return one_point_scenario(one_point_grid(args.system, args.b_max, NAME, unit="Hz"), NAME)


def _line(r: dict) -> str:
    return (f"{r['scheme']:<34}{r['cost']:>8.4f} ± {r['cost_ci95']:<7.3f}"
            f"exp {r['expected_cost']:<8.4f}vs {r['versus']} {r['diff_mean']:+.5f} ± "
            f"{r['diff_ci95']:.5f} {r['verdict']:<7}{r['us_per_cycle']:>9.1f} µs/cycle "
            f"(compile {r['compile_s']:.0f} s)")  # fmt: skip


if __name__ == "__main__":
    main()
