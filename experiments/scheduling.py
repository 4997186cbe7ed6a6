"""Figure: bandwidth allocation vs transmission scheduling (model §3.6 `drl`, §3.7
`scheduling`).

Mean per-cycle cost over B_max ∈ {20, 30, 40, 50, 60, 80, 100} kHz of the PPO
allocation agent (`drl`: Gaussian action → paper eq. B_k), the PPO scheduling agent
(`scheduling`: K Bernoulli actions, the scheduled sensors split B_max equally) and
equal allocation, all evaluated on the same draws.

    python -m experiments.scheduling [--quick] [--out DIR] [--seed 0] [--preset tuned]

Full mode: 3 training seeds per point, 4e5 steps each (model §4), 1000 evaluation
episodes; both agents use the "tuned" PPO preset, as the `drl` of every cost figure
(--preset paper: model §4's hyperparameters exactly). --quick: 2 points, the figure
scripts' quick budget (`budgets.budget`: 512 steps, 1 seed, 16 episodes; a smoke run).
Writes scheduling.csv, scheduling.png and scheduling.json to DIR (runs/scheduling).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from experiments import budgets, plotting, setup
from sc3jax.agents import ppo
from sc3jax.evaluation import sweep

NAME = "scheduling"
B_MAX_KHZ = (20, 30, 40, 50, 60, 80, 100)
QUICK_B_MAX_KHZ = (40, 80)
SCHEMES = ("drl", "scheduling", "equal")


def _add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="tuned", choices=sorted(ppo.PRESETS),
                   help="PPO preset shared by both agents (ppo.PRESETS)")  # fmt: skip
    p.add_argument("--B-max-khz", type=float, nargs="+", default=None,
                   help="override the B_max grid (kHz)")  # fmt: skip
    p.add_argument("--seeds", type=int, default=None, help="override the training seeds")
    p.add_argument("--total-steps", type=int, default=None, help="override the PPO budget")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The common options (`setup.parse_args`; the chunk size defaults to the whole grid,
    at most 8 points) and the options of this figure."""
    return setup.parse_args(__doc__.splitlines()[0], argv, _add_options, name=NAME)


def settings(args: argparse.Namespace) -> dict[str, Any]:
    """Grid, budgets and the two PPO configs (same hyperparameters, different action)."""
    b = budgets.budget(args.quick)
    budget = {k: b[k] for k in (*budgets.PPO_FIELDS, "seeds", "episodes")}
    khz = QUICK_B_MAX_KHZ if args.quick else B_MAX_KHZ
    if args.B_max_khz:
        khz = tuple(args.B_max_khz)
    if args.seeds is not None:
        budget["seeds"] = args.seeds
    if args.total_steps is not None:
        budget["total_steps"] = args.total_steps
    base = budgets.ppo_config(args.quick, args.preset, total_steps=budget["total_steps"])
    if not args.quick:
        base = dataclasses.replace(base, progress_every=max(1, base.num_updates // 10))
    return {
        "B_max_khz": khz,
        "budget": budget,
        "configs": {
            "drl": base,
            "scheduling": dataclasses.replace(base, action="scheduling"),
        },
    }


def _config_tag(config: ppo.PPOConfig) -> str:
    """Short hash of the config: sweep chunks are cached per config (resume-safe)."""
    return hashlib.sha256(repr(config).encode()).hexdigest()[:10]


def cost_table(rows: list[dict]) -> dict[str, dict[str, Any]]:
    """B_max (kHz) -> scheme -> {cost, ci95, diverged} (None where not run)."""
    table = {f"{r['B_max_khz']:g}": {s: None for s in SCHEMES} for r in rows}
    for r in rows:
        table[f"{r['B_max_khz']:g}"][r["scheme"]] = {
            "cost": r["cost_mean"], "ci95": r["cost_ci95"], "diverged": r["diverged"],
        }  # fmt: skip
    return table


def run(args: argparse.Namespace) -> dict[str, Any]:
    out = setup.out_dir(args, NAME)
    cfg = settings(args)
    budget = cfg["budget"]
    grid = sweep.Grid(axes={"B_max": tuple(k * 1e3 for k in cfg["B_max_khz"])})
    chunk_size = args.chunk_size or min(8, len(grid.points()))  # no padded (wasted) agents
    rows: list[dict] = []
    timings: dict[str, float] = {}
    for name, config in cfg["configs"].items():
        runner = sweep.drl_runner(config, seeds=budget["seeds"], episodes=budget["episodes"],
                                  train_seed=args.seed, name=name)  # fmt: skip
        schemes = ("drl", "equal") if name == "drl" else ("drl",)
        with setup.Timer() as t:
            rows += sweep.run_sweep(
                grid, schemes, out / f"sweep_{name}_{_config_tag(config)}", seed=args.seed,
                episodes=budget["episodes"], drl=runner, progress=False, chunk_size=chunk_size,
            )  # fmt: skip
        timings[name] = t.seconds
        print(f"[{NAME}] {name}: {t.seconds:.1f} s", flush=True)
    for row in rows:
        row["B_max_khz"] = float(row["B_max"]) / 1e3
    sweep.write_csv(rows, out / f"{NAME}.csv")
    main_rows = [r for r in rows if r["scheme"] in SCHEMES]
    plotting.plot_lines(
        main_rows, "B_max_khz", "cost_mean", out / f"{NAME}.png",
        xlabel="Bandwidth budget $B_{max}$ (kHz)", ylabel="Mean per-cycle cost",
        title="Bandwidth allocation vs transmission scheduling\n"
        f"({budget['episodes']} episodes; {budget['seeds']} seed(s) × "
        f"{budget['total_steps']:,} steps, preset {args.preset})", logy=True,
    )  # fmt: skip
    table = cost_table(main_rows)
    payload = {
        "figure": NAME,
        "quick": args.quick,
        "preset": args.preset,
        "seed": args.seed,
        "budget": budget,
        "B_max_khz": list(cfg["B_max_khz"]),
        "configs": {k: dataclasses.asdict(v) for k, v in cfg["configs"].items()},
        "seconds": timings,
        "cost": table,
        "rows": rows,
    }
    setup.write_json(out / f"{NAME}.json", payload)
    for khz, entry in table.items():
        text = "  ".join(
            f"{s} {e['cost']:.4g}±{e['ci95']:.2g}" for s, e in entry.items() if e is not None
        )
        print(f"[{NAME}] B_max {khz:>5} kHz: {text}", flush=True)
    print(f"[{NAME}] wrote {Path(out) / NAME}.{{csv,png,json}}", flush=True)
    return payload


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu()
    return run(parse_args(argv))


if __name__ == "__main__":
    main()
