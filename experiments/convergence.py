"""Figure: convergence of PPO training at B_max = 50 kHz (paper Fig. "convergence", §IV-B).

    python -m experiments.convergence [--quick] [--out DIR] [--seed 0]

Trains the seeds (full: 3 × 4e5 steps, "tuned" preset on the paper's hyperparameters)
with `agents.train_many` in one program and records, per PPO update (2048 env steps):
the mean per-cycle LQR cost of the training rollouts (stochastic policy, exploration
noise included) and the mean episode return Σ_t −c_t of the episodes that ended in the
update (≈ 51 episodes of ≤ 40 cycles; an episode stopped early as unstable has a
shorter, not a smaller, return). Both are shown as the mean over seeds with a 95%
Student-t CI band. The cost panel also shows the baselines' evaluation costs at 50 kHz
and the final deterministic agents' (`drl`, seeds pooled on the same draws) as lines.

Writes convergence.csv (one row per update: update, env_steps, <metric>_mean,
<metric>_ci95 and <metric>_seed<i> for cost, expected_cost, episode_return,
episode_length), convergence.png, convergence.json (config, final evaluation, scenario)
to DIR (runs/convergence).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from experiments import budgets, plotting, setup, sweeps, tables
from sc3jax import agents
from sc3jax.evaluation import evaluate, pooled
from sc3jax.evaluation.sweep import write_csv

NAME = "convergence"
DESCRIPTION = "PPO training convergence (B_max 50 kHz)"
B_MAX = 50e3
METRICS = ("cost", "expected_cost", "episode_return", "episode_length")
BASELINES = ("equal", "sensing", "communication", "greedy")
SPEC = sweeps.SweepSpec(axes={"B_max": (B_MAX,)}, quick={"B_max": (B_MAX,)}, schemes=BASELINES)


def curve_rows(metrics: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """Per update: env_steps, and mean / 95% t-CI over seeds / per-seed value of METRICS."""
    seeds, updates = np.asarray(metrics["cost"]).shape
    rows = []
    for u in range(updates):
        steps = int(np.asarray(metrics["env_steps"])[0, u])
        row: dict[str, Any] = {"update": u + 1, "env_steps": steps}
        for name in METRICS:
            vals = [float(v) for v in np.asarray(metrics[name])[:, u]]
            finite = [v for v in vals if math.isfinite(v)]
            row[f"{name}_mean"] = float(np.mean(finite)) if finite else None
            row[f"{name}_ci95"] = tables.t_ci95(finite)
            for i, v in enumerate(vals):
                row[f"{name}_seed{i}"] = v
        rows.append(row)
    return rows


def _band(ax: Any, rows: list[dict], name: str, label: str) -> None:
    plotting.draw_band(ax, [r["env_steps"] for r in rows], [r[f"{name}_mean"] for r in rows],
                       [r[f"{name}_ci95"] for r in rows], label, color="C0")  # fmt: skip


def draw(rows: list[dict], final: dict[str, dict], path: Any, title: str) -> None:
    """Left: training cost band and the final evaluation costs; right: episode return."""
    fig, (ax_c, ax_r) = plotting.new_figure(plotting.TWO_PANELS, ncols=2)
    _band(ax_c, rows, "cost", "PPO training rollouts (mean ± 95% CI)")
    colors = dict(zip(("drl", *BASELINES), ("C0", "C1", "C2", "C3", "C4"), strict=True))
    for scheme in ("drl", *BASELINES):
        suffix = " final agent" if scheme == "drl" else ""
        ax_c.axhline(final[scheme]["cost_mean"], ls="--", lw=0.9, color=colors[scheme],
                     label=f"{plotting.LABELS[scheme]}{suffix} (eval)")  # fmt: skip
    plotting.finish_axes(ax_c, "environment steps", "mean LQR cost per cycle", logy=True)
    _band(ax_r, rows, "episode_return", "PPO episode return (mean ± 95% CI)")
    plotting.finish_axes(ax_r, "environment steps",
                         "episode return $\\sum_t (-c_t)$ (≤ 40 cycles)")  # fmt: skip
    fig.suptitle(title, fontsize=10)
    plotting.save(fig, path)


def print_summary(rows: list[dict], final: dict[str, dict], b: dict[str, Any]) -> None:
    print(f"{DESCRIPTION}: per update, mean over {b['seeds']} seed(s) ± 95% CI")
    print(f"{'update':>7}{'env steps':>11}{'train cost':>22}{'episode return':>24}")
    step = max(1, len(rows) // 12)
    for r in rows[step - 1 :: step] if len(rows) > 12 else rows:
        cost = f"{r['cost_mean']:.4g} ± {r['cost_ci95']:.2g}"
        ret = f"{r['episode_return_mean']:.4g} ± {r['episode_return_ci95']:.2g}"
        print(f"{r['update']:>7}{r['env_steps']:>11}{cost:>22}{ret:>24}")
    print(f"final evaluation, {b['episodes']} episodes (same draws):")
    print(tables.final_table(final))


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu()
    clock = setup.RunClock()
    args = setup.parse_args(DESCRIPTION, argv, name=NAME)
    out = setup.out_dir(args, NAME)
    b = budgets.budget(args.quick)
    config = budgets.ppo_config(args.quick)
    scenario = SPEC.grid(args.quick).scenario({"B_max": B_MAX})
    keys = jax.random.split(jax.random.key(args.seed), b["seeds"])
    t0 = time.perf_counter()
    states, metrics = agents.train_many(keys, scenario, config)
    metrics = jax.device_get(metrics)
    train_seconds = time.perf_counter() - t0
    rows = curve_rows(metrics)

    # Final deterministic agents and the baselines, on the same evaluation draws.
    t0 = time.perf_counter()
    eval_key = jax.random.PRNGKey(args.seed)
    seeds = [
        evaluate(scenario, agents.as_scheme(agents.select_agent(states, i), config), eval_key,
                 episodes=b["episodes"], name=f"drl_seed{i}")
        for i in range(b["seeds"])
    ]  # fmt: skip
    drl = pooled("drl", seeds)
    base = sweeps.figure_sweep(args, out, SPEC)
    eval_seconds = time.perf_counter() - t0
    final = {"drl": drl.to_dict(), **{a.scheme: a.to_dict() for a in seeds}}
    for r in base.rows:
        final[r["scheme"]] = {k: r[k] for k in ("cost_mean", "cost_ci95", "diverged")}

    paths = setup.output_paths(out, NAME)
    write_csv(rows, paths["csv"])
    draw(rows, final, paths["png"],
         f"{DESCRIPTION}: {b['seeds']} seed(s) × {b['total_steps']:,} steps, "
         f"{config.batch_size} steps per update; eval {b['episodes']} episodes")  # fmt: skip
    print_summary(rows, final, b)
    run = clock.info(args.quick, b)
    payload_config = {"ppo": dataclasses.asdict(config), "seeds": b["seeds"],
                      "train_seed": args.seed, "eval_seed": args.seed,
                      "train_seconds": train_seconds, "eval_seconds": eval_seconds,
                      "baseline_sweep": sweeps.sweep_config(base, SPEC), **run}  # fmt: skip
    setup.write_json(paths["json"], {"figure": NAME, "config": payload_config,
                                     "final_evaluation": final,
                                     "scenario": scenario.to_dict()})  # fmt: skip
    print(f"wrote {out}/{NAME}.{{csv,png,json}} in {run['wall_seconds']:.1f} s "
          f"(training {train_seconds:.1f} s)")  # fmt: skip
    return {"rows": rows, "final": final, **paths}


if __name__ == "__main__":
    main()
