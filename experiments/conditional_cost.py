"""How much the conditional cost sharpens paired comparisons (model §7).

    python -m experiments.conditional_cost [--quick] [--out DIR] [--seed 0] [--episodes N]
        [--system paper] [--b-max 50] [--schemes greedy mpc]

At one point, two or more schemes (causal, or the `prescient` bound: it too allocates
from the hub's information, knowing future channels, which say nothing of the state
noise) are evaluated on the same episodes (key --seed;
`evaluate_many`, the episodes split over the cores). For each scheme after the first,
the paired difference to the first is taken twice, of the sampled per-cycle cost and of
the conditional cost (`loop.reward.conditional_cost`): mean, 95% CI and the standard
deviation of the per-episode differences, and their ratio (how many times narrower the
conditional CI is; its square: how many times fewer episodes it needs). Each scheme's
per-episode sampled − conditional cost is given too, with its 95% CI: the two have one
expectation, so the CI should cover 0. Writes conditional_cost.{csv,json} to DIR
(runs/conditional_cost).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import numpy as np

from experiments import setup

NAME = "conditional_cost"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = _parse(argv)
    setup.configure_cpu()  # one device per core: the episodes split over them
    import jax

    from sc3jax.evaluation import evaluate_many
    from sc3jax.evaluation.evaluate import paired_difference, paired_stats

    out = setup.out_dir(args, NAME)
    clock = setup.RunClock()
    results = evaluate_many(args.scenario, args.schemes, jax.random.key(args.seed),
                            args.episodes, split_episodes=True)  # fmt: skip
    reference = results[args.schemes[0]]
    rows = []
    for name, result in results.items():
        level = paired_stats(result.episode_cost, result.episode_conditional_cost)
        row = {"scheme": name, "versus": reference.scheme, "cost": result.cost_mean,
               "conditional_cost": result.conditional_cost, "sampled_minus_conditional":
               level[0], "sampled_minus_conditional_ci95": level[1]}  # fmt: skip
        if result is not reference:
            for metric in ("cost", "conditional_cost"):
                diff = paired_difference(result, reference, metric)
                row[f"{metric}_diff_mean"] = diff.diff_mean
                row[f"{metric}_diff_ci95"] = diff.diff_ci95
                row[f"{metric}_diff_sd"] = diff.diff_ci95 * np.sqrt(diff.episodes) / 1.96
                row[f"{metric}_verdict"] = diff.verdict
            row["sd_ratio"] = row["cost_diff_sd"] / row["conditional_cost_diff_sd"]
        rows.append(row)
        _print_row(row)
    paths = setup.output_paths(out, NAME)
    setup.write_rows_csv(paths["csv"], rows)
    budget = {"episodes": args.episodes, "system": args.system, "B_max": args.b_max,
              "schemes": list(args.schemes)}  # fmt: skip
    setup.write_json(paths["json"], {**clock.info(args.quick, budget), "rows": rows,
                                     "scenario": args.scenario.to_dict(),
                                     "seed": args.seed})  # fmt: skip
    print(f"wrote {paths['csv']} and {paths['json']} in {clock.seconds():.0f} s")
    return {"rows": rows}


def _print_row(row: dict[str, Any]) -> None:
    line = (f"{row['scheme']}: cost {row['cost']:.5g}, conditional {row['conditional_cost']:.5g}"
            f" (sampled − conditional {row['sampled_minus_conditional']:+.2g} ± "
            f"{row['sampled_minus_conditional_ci95']:.2g})")  # fmt: skip
    if "sd_ratio" in row:
        line += (f"; − {row['versus']}: sampled {row['cost_diff_mean']:+.4g} ± "
                 f"{row['cost_diff_ci95']:.2g} ({row['cost_verdict']}), conditional "
                 f"{row['conditional_cost_diff_mean']:+.4g} ± "
                 f"{row['conditional_cost_diff_ci95']:.2g} ({row['conditional_cost_verdict']}),"
                 f" standard deviation {row['sd_ratio']:.3g}× lower")  # fmt: skip
    print(line, flush=True)


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    """The flags, each checked before anything compiles (a bad one: usage error, exit 2)."""
    from experiments.apg_ablation import one_point_grid, one_point_scenario
    from sc3jax.loop.scenario import SYSTEMS
    from sc3jax.schemes.registry import scheme_names

    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument("--episodes", type=int, default=None, help="default 1000 (--quick 8)")
        p.add_argument("--system", default="paper", choices=SYSTEMS)
        p.add_argument("--b-max", type=float, default=50.0, help="bandwidth budget in kHz")
        p.add_argument("--schemes", nargs="+", default=["greedy", "mpc"],
                       help="registered schemes, the first the reference "
                            "(default: greedy mpc)")  # fmt: skip

    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    if args.episodes is None:
        args.episodes = 8 if args.quick else 1000
    if args.episodes < 2:
        setup.usage_error(NAME, f"--episodes: must be >= 2 (a CI needs two), got {args.episodes}")
    if len(args.schemes) < 2 or len(set(args.schemes)) != len(args.schemes):
        setup.usage_error(NAME, f"--schemes: two or more different schemes, got {args.schemes}")
    for name in args.schemes:
        if name not in scheme_names():
            setup.usage_error(NAME, f"--schemes: {name!r} is not a registered scheme "
                                    f"({', '.join(scheme_names())})")  # fmt: skip
    args.scenario = one_point_scenario(one_point_grid(args.system, args.b_max, NAME), NAME)
    return args


if __name__ == "__main__":
    main()
