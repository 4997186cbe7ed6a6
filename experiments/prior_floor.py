"""What the residual policy's prior floor costs: the untrained residual actor's expected
cost tr(M P_t) per cycle against its prior's own allocation (model §6.4).

    python -m experiments.prior_floor [--quick] [--out DIR] [--seed 0] [--episodes N]
        [--system k10] [--b-max 200e3] [--prior mpc] [--floors 1e-4 1e-7]

The residual policy allocates softmax(log max(w, floor) + z); with a zero correction z
a sensor the prior switches off (w = 0) still gets floor·B_max, below every rate's onset,
and the others lose it. Along the prior's own episodes (key --seed, with an evaluation's
episode, cycle and scheme keys, `run_episode`'s), each cycle's posterior expected cost
of the floored split (eq. B_k of `shares_to_action`, as the actor plays it) is paired with
that of the prior's bandwidths on the same state: the table gives the mean difference
(95% CI over episodes; an episode with a non-finite cost is counted and left
out), and how many sensors the prior switches off per cycle. Writes
prior_floor.{csv,json} to DIR (runs/prior_floor).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import numpy as np

from experiments import setup
from sc3jax.evaluation.sweep import write_csv

NAME = "prior_floor"
DEFAULT_FLOORS = (1e-4, 1e-7)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    setup.configure_cpu(sharded=False)
    import jax

    from sc3jax.evaluation.evaluate import paired_stats

    args = _parse(argv)
    out = setup.out_dir(args, NAME)
    clock = setup.RunClock()
    costs = _floor_costs(args.scenario, args.prior, tuple(args.floors), args.episodes,
                         jax.random.key(args.seed))  # fmt: skip
    costs = jax.tree.map(np.asarray, costs)
    switched_off = float(costs["switched_off"].mean())
    prior_per_episode = costs["prior"].mean(axis=1)
    rows = []
    for floor, cost in zip(args.floors, costs["floored"], strict=True):
        # an episode with a non-finite cost (a diverged loop) is left out and counted
        diff_mean, diff_ci95, finite = paired_stats(cost.mean(axis=1), prior_per_episode)
        rows.append({
            "prior": args.prior, "floor": floor,
            "prior_cost": float(np.nanmean(prior_per_episode)), "diff_mean": diff_mean,
            "diff_ci95": diff_ci95, "nonfinite_episodes": args.episodes - finite,
            "switched_off_per_cycle": switched_off,
        })  # fmt: skip
        r = rows[-1]
        print(f"floor {floor:<8g} tr(M P) − the prior's {r['diff_mean']:+.3e} ± "
              f"{r['diff_ci95']:.1e} (prior {r['prior_cost']:.5f}; {switched_off:.2f} "
              f"sensors off per cycle; {r['nonfinite_episodes']} non-finite episodes)",
              flush=True)  # fmt: skip
    paths = setup.output_paths(out, NAME)
    write_csv(rows, paths["csv"])
    budget = {"episodes": args.episodes, "system": args.system, "B_max": args.b_max,
              "prior": args.prior, "floors": list(args.floors)}  # fmt: skip
    setup.write_json(paths["json"], {**clock.info(args.quick, budget), "rows": rows})
    return {"rows": rows}


def _floor_costs(scenario, prior: str, floors: tuple[float, ...], episodes: int, key):
    """Per cycle (episodes, horizon): the prior's tr(M P_t), each floor's (floors, ...),
    and the number of sensors the prior gives no bandwidth, along the prior's episodes."""
    import jax
    import jax.numpy as jnp

    from sc3jax import env
    from sc3jax.agents.apg import residual_shares
    from sc3jax.loop.wrappers import action_to_bandwidth, shares_to_action
    from sc3jax.schemes import planning
    from sc3jax.schemes.episode import cycle_keys, scheme_key
    from sc3jax.schemes.registry import get_scheme

    s = scenario
    allocate = get_scheme(prior)

    def cost(B, state):
        return planning.expected_cost(env.posterior_cov(B, state, s), s)

    def cycle(state, cycle_key):
        B = allocate(scheme_key(cycle_key), state, s)
        shares = planning.bandwidth_shares(B)
        zero = jnp.zeros_like(shares)
        floored = jnp.stack([
            cost(action_to_bandwidth(shares_to_action(residual_shares(shares, zero, f)),
                                     s.B_max), state)
            for f in floors
        ])  # fmt: skip
        record = {"prior": cost(B, state), "floored": floored, "switched_off": jnp.sum(B == 0)}
        return env.step_bandwidth(cycle_key, state, B, s)[0], record

    def episode(episode_key):  # `run_episode`'s keys, recording the pre-step states' costs
        k_reset, keys = cycle_keys(episode_key, s)
        return jax.lax.scan(cycle, env.reset(k_reset, s)[0], keys)[1]

    records = jax.jit(jax.vmap(episode))(jax.random.split(key, episodes))
    records["floored"] = jnp.moveaxis(records["floored"], -1, 0)
    return records


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    """The flags, each checked before anything compiles (a bad one: usage error, exit 2)."""
    from experiments.apg_ablation import one_point_grid, one_point_scenario
    from sc3jax.agents.apg import MAX_PRIOR_FLOOR, APGConfig
    from sc3jax.loop.scenario import SYSTEMS
    from sc3jax.schemes.registry import causal_scheme_names, is_causal_scheme

    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument("--episodes", type=int, default=None, help="default 16 (--quick 2)")
        p.add_argument("--system", default="k10", choices=SYSTEMS)
        p.add_argument("--b-max", type=float, default=200e3, help="bandwidth budget in Hz")
        p.add_argument("--prior", default="mpc", help="the causal scheme the residual corrects")
        p.add_argument("--floors", type=float, nargs="+", default=list(DEFAULT_FLOORS),
                       help=f"prior floors in (0, {MAX_PRIOR_FLOOR:g}]")  # fmt: skip

    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    if args.episodes is None:
        args.episodes = 2 if args.quick else 16
    if args.episodes < 2:
        setup.usage_error(NAME, f"--episodes: must be >= 2 (a CI needs two), got {args.episodes}")
    if not is_causal_scheme(args.prior):
        causal = ", ".join(causal_scheme_names())
        setup.usage_error(NAME, f"--prior: must be a causal registered scheme ({causal}), "
                                f"got {args.prior!r}")  # fmt: skip
    for floor in args.floors:  # the residual config's own rule (range, float32)
        try:
            APGConfig(network="tokens", normalize_obs=False, prior=args.prior, prior_floor=floor)
        except ValueError as error:
            setup.usage_error(NAME, f"--floors: {error}")
    # a bad budget: usage error before anything compiles
    grid = one_point_grid(args.system, args.b_max, NAME, unit="Hz")
    args.scenario = one_point_scenario(grid, NAME)
    return args


if __name__ == "__main__":
    main()
