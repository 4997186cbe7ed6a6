"""A policy that transfers across K: the sensor-token APG actor trained at one number of
sensors, evaluated unchanged at others, and trained at each (model §6.4).

    python -m experiments.transfer [--quick] [--out DIR] [--seed 0]
        [--sensors 4 10 20 50 100] [--train-at 4 10 20] [--transfer-from 10]
        [--khz-per-sensor 5] [--episodes 1000] [--steps 1200000] [--seeds 1]
        [--distill-steps 100] [--teacher greedy] [--prior ''] [--hidden 64] [--learning-rate 1e-3]
        [--greedy-max 20]

Scenarios: K sensors observing the paper's 4-state plant (`paper_scenario(num_sensors=K)`,
sensor k reads state k mod 4, positions uniform in the disc), with the same budget per
sensor, B_max = `--khz-per-sensor` · K kHz (5 kHz: the K = 10 figure's 50 kHz point).
`--seeds` token agents (`agents.make_config("apg", "tokens")`: `--distill-steps` DAgger
steps from `--teacher`, then `--steps` env steps of the analytic gradient; with `--prior
greedy` the residual token policy that corrects greedy's allocation, model §6.4; training
keys from `--seed`) are trained at each K of `--train-at` and at `--transfer-from`. At every
K of `--sensors`, on the same `--episodes` episodes (evaluation key `--seed` + 1): the
references equal, sensing, communication and greedy
(greedy up to `--greedy-max` sensors: it costs ~20 ms per env-cycle at K = 50 and ~60 ms
at K = 100 on one core, README "Time per cycle"), the agent trained at `--transfer-from`
("transfer", unchanged) and the agent trained at that K ("native", where one was).
Reported per (K, agent, seed): the paired difference to each reference (mean, 95% CI,
verdict). Writes transfer.{csv,json} to DIR (runs/transfer).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from experiments import setup

NAME = "transfer"
REFERENCES = ("equal", "sensing", "communication", "greedy")
FULL = {"sensors": [4, 10, 20, 50, 100], "train_at": [4, 10, 20], "transfer_from": 10,
        "episodes": 1000, "steps": 1_200_000, "seeds": 1, "distill_steps": 100}  # fmt: skip
QUICK = {"sensors": [4, 8], "train_at": [8], "transfer_from": 4, "episodes": 16,
         "steps": 2048, "seeds": 1, "distill_steps": 2}  # fmt: skip


def _parse(argv: Sequence[str] | None):
    def add(p):
        p.add_argument("--sensors", type=int, nargs="+", default=None)
        p.add_argument("--train-at", type=int, nargs="*", default=None)
        p.add_argument("--transfer-from", type=int, default=None)
        p.add_argument("--khz-per-sensor", type=float, default=5.0)
        p.add_argument("--episodes", type=int, default=None)
        p.add_argument("--steps", type=int, default=None)
        p.add_argument("--seeds", type=int, default=None)
        p.add_argument("--distill-steps", type=int, default=None)
        p.add_argument("--teacher", default="greedy", help="DAgger teacher (a causal scheme)")
        p.add_argument("--prior", default="", help="scheme the token actor corrects ('': none)")
        p.add_argument("--hidden", type=int, default=64)
        p.add_argument("--learning-rate", type=float, default=1e-3, help="Adam step size")
        p.add_argument("--greedy-max", type=int, default=20,
                       help="largest K at which greedy is evaluated")  # fmt: skip

    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    defaults = QUICK if args.quick else FULL
    for name, value in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    for name in ("sensors", "train_at"):
        if any(k < 1 for k in getattr(args, name)):
            setup.usage_error(NAME, f"--{name.replace('_', '-')}: every K must be >= 1")
    minimum = {"transfer_from": 1, "episodes": 2, "steps": 1, "seeds": 1, "distill_steps": 0,
               "hidden": 1}  # fmt: skip
    for name, low in minimum.items():
        if getattr(args, name) < low:
            setup.usage_error(NAME, f"--{name.replace('_', '-')}: must be >= {low}")
    if not args.khz_per_sensor > 0:
        setup.usage_error(NAME, "--khz-per-sensor: must be > 0")
    return args


def _scenario(num_sensors: int, khz_per_sensor: float):
    from sc3jax.loop.scenario import paper_scenario

    return paper_scenario(num_sensors=num_sensors, B_max=khz_per_sensor * 1e3 * num_sensors)


def _train(args, budget: dict[str, Any]) -> tuple[Any, dict[int, Any]]:
    """{K: seed-batched train state} for every training K, and the config."""
    import jax

    from sc3jax import agents

    config = agents.make_config("apg", "tokens", total_steps=args.steps, hidden=args.hidden,
                                distill_steps=args.distill_steps, teacher=args.teacher,
                                prior=args.prior, learning_rate=args.learning_rate)  # fmt: skip
    keys = jax.random.split(jax.random.key(args.seed), args.seeds)
    trained = {}
    for K in sorted({*args.train_at, args.transfer_from}):
        with setup.Timer() as timer:
            states, _ = agents.train_many(keys, _scenario(K, args.khz_per_sensor), config)
            jax.block_until_ready(states)
        trained[K] = states
        budget[f"train_seconds_K{K}"] = timer.seconds
        print(f"[transfer] trained {args.seeds} token agent(s) at K = {K} in "
              f"{timer.seconds:.0f} s", flush=True)  # fmt: skip
    return config, trained


def _rows_at(K: int, args, config, trained: dict[int, Any], budget: dict) -> list[dict]:
    """The references and the agents at K sensors, paired on one set of episodes."""
    import jax

    from sc3jax import agents
    from sc3jax.evaluation import evaluate, paired_difference
    from sc3jax.evaluation.evaluate import paired_verdict

    scenario = _scenario(K, args.khz_per_sensor)
    key = jax.random.key(args.seed + 1)
    point = {"num_sensors": K, "B_max": float(scenario.B_max), "episodes": args.episodes}
    refs, rows = {}, []
    for name in REFERENCES:
        if name == "greedy" and K > args.greedy_max:
            continue
        with setup.Timer() as timer:
            refs[name] = evaluate(scenario, name, key, args.episodes)
        rows.append({**point, "scheme": name, "trained_at": "", "cost_mean": refs[name].cost_mean,
                     "cost_ci95": refs[name].cost_ci95, "diverged": refs[name].diverged,
                     "eval_seconds": timer.seconds})  # fmt: skip
    learned = [("transfer", args.transfer_from)]
    if K in args.train_at and K != args.transfer_from:
        learned.append(("native", K))
    for label, trained_at in learned:
        for seed in range(args.seeds):
            state = agents.select_agent(trained[trained_at], seed)
            name = f"{label}_seed{seed}"
            with setup.Timer() as timer:
                result = evaluate(scenario, agents.as_scheme(state, config, name), key,
                                  args.episodes)  # fmt: skip
            row = {**point, "scheme": name, "trained_at": trained_at,
                   "cost_mean": result.cost_mean, "cost_ci95": result.cost_ci95,
                   "diverged": result.diverged, "eval_seconds": timer.seconds}  # fmt: skip
            for ref, ref_result in refs.items():
                diff = paired_difference(result, ref_result)
                row[f"vs_{ref}_mean"], row[f"vs_{ref}_ci95"] = diff.diff_mean, diff.diff_ci95
                row[f"vs_{ref}"] = paired_verdict(diff.diff_mean, diff.diff_ci95)
            rows.append(row)
            verdicts = {ref: row[f"vs_{ref}"] for ref in refs}
            costs = {r: round(v.cost_mean, 4) for r, v in refs.items()}
            print(f"[transfer] K = {K}: {name} (trained at {trained_at}) {result.cost_mean:.4g} "
                  f"vs {verdicts}; references {costs}", flush=True)  # fmt: skip
    return rows


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = _parse(argv)
    setup.configure_cpu(sharded=args.seeds > 1)  # `train_many` shards several seeds
    clock = setup.RunClock()
    out = setup.out_dir(args, NAME)
    budget: dict[str, Any] = {"seeds": args.seeds, "steps": args.steps,
                              "episodes": args.episodes, "distill_steps": args.distill_steps,
                              "khz_per_sensor": args.khz_per_sensor}  # fmt: skip
    try:
        config, trained = _train(args, budget)
    except ValueError as error:  # the config's own checks (e.g. the teacher), one line
        setup.usage_error(NAME, str(error))
    rows = [row for K in args.sensors for row in _rows_at(K, args, config, trained, budget)]
    paths = setup.output_paths(out, NAME)
    setup.write_rows_csv(paths["csv"], rows)
    payload = {"rows": rows, "config": str(config), "run": clock.info(args.quick, budget),
               "seed": args.seed}  # fmt: skip
    setup.write_json(paths["json"], payload)
    print(f"wrote {paths['csv']}")
    return payload


if __name__ == "__main__":
    main()
