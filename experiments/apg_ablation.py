"""Which APG settings matter? Variants of the default agent at one point, paired with the first.

    python -m experiments.apg_ablation [--quick] [--out DIR] [--seed 0] [--train-seed N]
        [--system k10] [--b-max KHZ (100)] [--variant JSON ...] [--seeds 4]
        [--episodes 1000] [--references greedy] [--reference-cache DIR]
        [--validation-episodes E (0: none)] [--num-sensors K] [--num-states N]

Each `--variant` is a JSON object of `APGConfig` fields over the preset `best` (`{}` is
the default agent itself, what `sc3jax train` trains); the first variant is the base.
Every variant trains `--seeds` agents from the same training keys (split(key(N), --seeds),
N = `--train-seed`, default `--seed`; another N adds seeds to a finished run) in one
vmapped program, and every agent and every `--references` scheme (causal, registered) is
evaluated on the same `--episodes` episodes (evaluation key `--seed` + 1, never a
training key; best_learned's episodes), the references read from `--reference-cache`
(default DIR/references; best_learned's cache: the same point, schemes in the same
order, key and episodes read its files back, e.g. its K = 10 mpc). Reported per variant
and seed: the cost, the paired difference to the base agent of the same seed (the same
training key, so the settings are the only difference) and to each reference; per
variant, the paired difference of its seed-averaged agent to the base's (mean over seeds
per episode).
With `--validation-episodes E` every agent is also evaluated on E episodes of key
`--seed` + 2 (neither a training nor the evaluation key), and the variants are selected
among as `sc3jax train --select` does (`evaluation.selection`: the base kept unless
another beats it there), once on the seeds pooled and once per seed; the JSON's
"selection" holds both, with every candidate's validation cost.
`--num-sensors` / `--num-states` size the built-in system as `sc3jax evaluate`'s do
(K sensors on the system's plant; only the random system k10 takes another n, e.g.
K = n = 7 between the paper's 4 and k10's 10).
Default variants: the base, hidden 128, window 32 with twice the env steps (the same
gradient steps, each seeing twice as far ahead), `anneal_lr`, and learning rate 2e-3.
Writes apg_ablation.{csv,json} to DIR (runs/apg_ablation).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from typing import Any

from experiments import setup, sweeps
from sc3jax.agents import APGConfig
from sc3jax.agents.apg import PRESETS
from sc3jax.loop.scenario import SYSTEMS

NAME = "apg_ablation"
DEFAULT_VARIANTS = ('{}', '{"hidden": 128}', '{"window": 32, "total_steps": 4000000}',
                    '{"anneal_lr": true}', '{"learning_rate": 0.002}')  # fmt: skip
QUICK_VARIANTS = ("{}", '{"window": 8}')
#: Quick mode's budget, under every variant's fields: 8 gradient steps of 8 environments.
QUICK_BASE = {"total_steps": 1024, "num_envs": 8}
QUICK = {"seeds": 2, "episodes": 8}
QUICK_POINT = {"system": "paper", "b_max": 50.0}
FULL_POINT = {"system": "k10", "b_max": 100.0}
FULL = {"seeds": 4, "episodes": 1000}  # 4 agents: a multiple of 2 cores, none padded


def _parse(argv: Sequence[str] | None):
    def add(p):
        p.add_argument("--system", default=None, choices=SYSTEMS, help="default k10 (quick: paper)")
        p.add_argument("--b-max", type=float, default=None, metavar="KHZ",
                       help="default 100 (quick: 50)")  # fmt: skip
        p.add_argument("--variant", action="append", default=None, metavar="JSON",
                       help="APGConfig fields over preset best (repeat; first: base)")  # fmt: skip
        p.add_argument("--references", nargs="+", default=["greedy"], metavar="SCHEME")
        sweeps.add_reference_cache_arg(p)
        p.add_argument("--train-seed", type=setup.seed_int, default=None, metavar="N",
                       help="training keys split(key(N), --seeds) (default --seed; the "
                            "evaluation key stays --seed + 1)")  # fmt: skip
        for name in FULL:
            p.add_argument("--" + name, type=int, default=None)
        p.add_argument("--num-sensors", type=int, default=None, metavar="K",
                       help="sensors of the built-in system (default: its own)")  # fmt: skip
        p.add_argument("--num-states", type=int, default=None, metavar="N",
                       help="states of the built-in system (default: its own)")  # fmt: skip
        p.add_argument("--validation-episodes", type=int, default=0, metavar="E",
                       help="also select among the variants on E episodes of key --seed + 2 "
                            "(0: no selection)")  # fmt: skip

    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    for name, value in (QUICK if args.quick else FULL).items():
        if getattr(args, name) is None:
            setattr(args, name, value)
        low = 2 if name == "episodes" else 1
        if getattr(args, name) < low:
            setup.usage_error(NAME, f"--{name}: must be >= {low}")
    if args.validation_episodes == 1 or args.validation_episodes < 0:
        setup.usage_error(NAME, "--validation-episodes: must be 0 (none) or >= 2")
    args.train_seed = args.seed if args.train_seed is None else args.train_seed
    point = QUICK_POINT if args.quick else FULL_POINT
    args.system = args.system or point["system"]
    args.b_max = point["b_max"] if args.b_max is None else args.b_max
    sizes = {name: getattr(args, name) for name in ("num_sensors", "num_states")
             if getattr(args, name) is not None}  # fmt: skip
    _check_sizes(args.system, sizes)
    args.grid = one_point_grid(args.system, args.b_max, sizes=sizes)
    _check_references(args.references)
    sweeps.check_reference_cache(NAME, args.reference_cache)
    texts = args.variant or (QUICK_VARIANTS if args.quick else DEFAULT_VARIANTS)
    args.variants = [parse_variant(text, QUICK_BASE if args.quick else {}) for text in texts]
    fields = [v[0] for v in args.variants]
    if len({json.dumps(f, sort_keys=True) for f in fields}) < len(fields):
        setup.usage_error(NAME, "--variant: every variant must differ (a repeat pairs to 0)")
    return args


#: Hz per unit of a --b-max flag.
BUDGET_UNITS = {"Hz": 1.0, "kHz": 1e3}


def one_point_grid(system: str, b_max: float, script: str = NAME, unit: str = "kHz",
                   sizes: dict[str, int] | None = None):  # fmt: skip
    """The one-point grid (--system, --b-max in `unit`, the system's `sizes`), checked as
    a sweep's axis is; a bad value is `script`'s usage error."""
    from sc3jax.evaluation.sweep import Grid

    if not 0 < b_max < float("inf"):
        setup.usage_error(script, f"--b-max: must be a finite number of {unit} > 0, got {b_max}")
    try:
        return Grid(axes={"B_max": (b_max * BUDGET_UNITS[unit],)}, system=system,
                    overrides=dict(sizes or {}))  # fmt: skip
    except ValueError as err:
        setup.usage_error(script, f"--b-max: {err}")


def one_point_scenario(grid, script: str = NAME):
    """The scenario of `one_point_grid`'s point; a budget the compute dtype cannot hold is
    `script`'s usage error naming --b-max."""
    (point,) = grid.points()
    try:
        return grid.scenario(point)
    except ValueError as err:
        setup.usage_error(script, f"--b-max: {err}")


def _check_sizes(system: str, sizes: dict[str, int]) -> None:
    """--num-sensors / --num-states: a system the built-in scenario can be sized to, else
    the usage error naming them (before anything compiles)."""
    from sc3jax.loop.scenario import paper_scenario

    try:
        paper_scenario(system=system, **sizes)
    except (TypeError, ValueError) as err:
        flag = "--num-states" if str(err).startswith("num_states") else "--num-sensors"
        setup.usage_error(NAME, f"{flag}: {err}")


def _check_references(names: Sequence[str]) -> None:
    from sc3jax.schemes.registry import causal_scheme_names, is_causal_scheme

    causal = causal_scheme_names()
    for name in names:
        if not is_causal_scheme(name):
            setup.usage_error(NAME, f"--references: {name!r} is not a causal registered "
                                    f"scheme; one of {', '.join(causal)}")  # fmt: skip


def parse_variant(
    text: str, base: dict[str, Any] | None = None, script: str = NAME
) -> tuple[dict[str, Any], APGConfig]:
    """(the variant's fields, its checked `APGConfig`: preset best, then `base` (e.g. the
    quick budget), then the fields); a bad one is `script`'s usage error naming it."""
    try:
        fields = json.loads(text)
    except json.JSONDecodeError as err:
        setup.usage_error(script, f"--variant {text!r}: not JSON ({err})")
    if not isinstance(fields, dict):
        setup.usage_error(script, f"--variant {text!r}: must be a JSON object of APGConfig fields")
    known = {f.name for f in dataclasses.fields(APGConfig)}
    unknown = sorted(set(fields) - known)
    if unknown:
        setup.usage_error(script, f"--variant {text!r}: unknown APGConfig field(s) {unknown}; "
                                  f"fields are {sorted(known)}")  # fmt: skip
    try:
        config = APGConfig(**{**PRESETS["best"], **(base or {}), **fields})
    except (TypeError, ValueError) as err:
        setup.usage_error(script, f"--variant {text!r}: {err}")
    return fields, config


def _label(fields: dict[str, Any]) -> str:
    """A variant's name in the tables: its fields, or "best" (the preset itself) for none."""
    return ", ".join(f"{k}={v}" for k, v in fields.items()) or "best"


def _seed_rows(
    label: str, results: list, base: list, refs: dict[str, Any], train_seed: int
) -> list[dict]:
    """One row per seed (`seed` i: training key split(key(train_seed), n)[i]): its cost
    and its paired differences to the base's agent of the same seed and to every
    reference (mean, 95% CI, verdict), in the sampled cost and, as `vs_<ref>_cond_*`, in
    the conditional cost (model §7; empty for a reference read back from a cache written
    before conditional costs were kept)."""
    from sc3jax.evaluation.evaluate import paired_difference

    rows = []
    for seed, (result, base_result) in enumerate(zip(results, base, strict=True)):
        row = {"variant": label, "train_seed": train_seed, "seed": seed,
               "cost_mean": result.cost_mean, "cost_ci95": result.cost_ci95,
               "conditional_cost": result.conditional_cost,
               "diverged": result.diverged}  # fmt: skip
        for ref_name, ref in (("base", base_result), *refs.items()):
            for metric, suffix in (("cost", ""), ("conditional_cost", "_cond")):
                diff = paired_difference(result, ref, metric)
                recorded = diff.episodes >= 2
                row[f"vs_{ref_name}{suffix}_mean"] = diff.diff_mean if recorded else None
                row[f"vs_{ref_name}{suffix}_ci95"] = diff.diff_ci95 if recorded else None
                row[f"vs_{ref_name}{suffix}"] = diff.verdict if recorded else None
        rows.append(row)
    return rows


def _selections(validation: dict[str, list], seed: int, episodes: int) -> dict[str, Any]:
    """`select_candidate` among the variants (the base first) on their validation
    evaluations: the seeds pooled, and each seed alone (what a one-seed `sc3jax train
    --select` run keeps); printed and returned as a JSON record."""
    from sc3jax.evaluation.selection import select_candidate

    pooled_choice = select_candidate(validation)
    seeds = len(next(iter(validation.values())))
    per_seed = [select_candidate({label: [results[i]] for label, results in validation.items()})
                for i in range(seeds)]  # fmt: skip
    print(f"seeds pooled: {pooled_choice.summary_line()}")
    for i, choice in enumerate(per_seed):
        print(f"seed {i}: {choice.summary_line()}")
    return {"validation_seed": seed, "validation_episodes": episodes,
            "pooled": pooled_choice.to_dict(),
            "per_seed": [choice.to_dict() for choice in per_seed]}  # fmt: skip


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = _parse(argv)
    setup.configure_cpu()  # one device per core: `train_many` shards the agents over them
    # on the host, before anything compiles (configured first: it makes arrays)
    scenario = one_point_scenario(args.grid)
    import jax

    from sc3jax import agents
    from sc3jax.evaluation import evaluate, pooled
    from sc3jax.evaluation.evaluate import paired_difference
    from sc3jax.evaluation.selection import validate_candidates

    clock = setup.RunClock()
    out = setup.out_dir(args, NAME)
    eval_seed = args.seed + 1  # the agents' and the references' episodes
    eval_key = jax.random.key(eval_seed)
    cache = sweeps.reference_cache_dir(args, out)
    refs, read = sweeps.cached_references(scenario, args.references, eval_seed,
                                          args.episodes, cache)  # fmt: skip
    print(f"references {', '.join(refs)}: {'read back from' if read else 'written to'} {cache}")
    keys = jax.random.split(jax.random.key(args.train_seed), args.seeds)
    validation_seed = args.seed + 2  # the selection's episodes: no agent trains on them
    validation_key = jax.random.key(validation_seed)
    rows, base, summary, validation = [], None, [], {}
    for fields, config in args.variants:
        label = _label(fields)
        with setup.Timer() as timer:
            states, metrics = agents.train_many(keys, scenario, config)
            jax.block_until_ready(metrics)
        schemes = agents.seed_schemes(states, config, "apg")
        results = [evaluate(scenario, scheme, eval_key, args.episodes, split_episodes=True)
                   for scheme in schemes]  # fmt: skip
        if args.validation_episodes:
            validation.update(validate_candidates(scenario, {label: schemes}, validation_key,
                                                  args.validation_episodes,
                                                  split_episodes=True))  # fmt: skip
        if base is None:
            base = results
        rows += _seed_rows(label, results, base, refs, args.train_seed)
        averaged, conditional = (paired_difference(pooled(label, results), pooled("base", base),
                                                   metric)
                                 for metric in ("cost", "conditional_cost"))  # fmt: skip
        summary.append({"variant": label, "fields": fields, "config": dataclasses.asdict(config),
                        "train_seconds": timer.seconds, **averaged.to_dict(),
                        "verdict": averaged.verdict, "conditional": {
                            **conditional.to_dict(), "verdict": conditional.verdict}})  # fmt: skip
        print(f"{label}: trained {args.seeds} seeds in {timer.seconds:.0f} s; costs "
              f"{[round(r.cost_mean, 5) for r in results]}; seed-averaged − base "
              f"{averaged.diff_mean:+.5f} ± {averaged.diff_ci95:.5f} ({averaged.verdict}), "
              f"conditional cost {conditional.diff_mean:+.5f} ± {conditional.diff_ci95:.5f} "
              f"({conditional.verdict})", flush=True)  # fmt: skip
    paths = setup.output_paths(out, NAME)
    setup.write_rows_csv(paths["csv"], rows)
    references = {name: result.to_dict() for name, result in refs.items()}
    budget = {"seeds": args.seeds, "episodes": args.episodes, "system": args.system,
              "B_max": args.grid.points()[0]["B_max"], "references": references,
              "references_read": read}  # fmt: skip
    payload = {"rows": rows, "variants": summary, "run": clock.info(args.quick, budget),
               "scenario": scenario.to_dict(), "seed": args.seed,
               "train_seed": args.train_seed}  # fmt: skip
    if validation:
        payload["selection"] = _selections(validation, validation_seed, args.validation_episodes)
    setup.write_json(paths["json"], payload)
    print(f"wrote {paths['csv']} and {paths['json']} in {clock.seconds():.0f} s")
    return payload


if __name__ == "__main__":
    main()
