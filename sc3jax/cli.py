"""Command line: `sc3jax evaluate`, `sc3jax train`, `sc3jax sweep`.

Run `sc3jax <command> --help` for the options. Scheme, agent, preset, system and
grid-axis choices come from the registries; every field of every agent's config
is a flag (`--learning-rate`, `--policy-delay`, ...), checked against the agent
that `--algo` picks. List options take commas, spaces or both
(`--schemes equal,greedy full`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

import jax

import sc3jax
from sc3jax import agents, devices
from sc3jax.configure import configure_compile_cache, configure_cpu, initialize_distributed
from sc3jax.evaluation import PAIRED_METRICS, sweep
from sc3jax.files import atomic_target, json_text, versions, write_atomic
from sc3jax.loop.scenario import SYSTEMS
from sc3jax.schemes import scheme_names

#: Prefix of the argparse destinations of the generated agent-config flags.
_FIELD_DEST = "field_"


def _scenario(args: argparse.Namespace):
    from sc3jax.loop.scenario import Scenario, paper_scenario

    overrides: dict[str, Any] = {}
    if args.b_max is not None:
        overrides["B_max"] = args.b_max
    if args.scenario:
        _no_sizes_with_a_file(args)
        scenario = Scenario.from_json(args.scenario)
        if overrides:
            data = {**scenario.to_dict(), **overrides}
            scenario = Scenario.from_dict(data)
        return scenario
    return paper_scenario(scenario_seed=args.scenario_seed, system=args.system,
                          num_sensors=args.num_sensors, num_states=args.num_states,
                          **overrides)  # fmt: skip


def _no_sizes_with_a_file(args: argparse.Namespace) -> None:
    """--num-sensors/--num-states size the built-in scenario only: a file has its own."""
    if args.num_sensors is not None or args.num_states is not None:
        raise ValueError(
            "--num-sensors/--num-states: size the built-in scenario; a "
            "--scenario file fixes its own sizes"
        )


def _unusable_dir(out: Path) -> str | None:
    """Why `out` cannot be an output directory (None if it can: it is made if missing)."""
    if out.exists() and not out.is_dir():
        return f"{out} is a file, not a directory"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        return f"cannot create the directory {out} ({err.strerror})"
    if not os.access(out, os.W_OK | os.X_OK):
        return f"the directory {out} is not writable"
    return None


def _out_dir(path: str, overwrite: bool, resume: bool = False) -> Path:
    """The output directory of a run, checked before any work: not a file, creatable and
    writable, and — unless `overwrite` (or `resume`, for a sweep that resumes its chunks) —
    empty, so that no earlier run is silently replaced. Raises a ValueError naming it."""
    out = Path(path)
    if out.is_dir() and any(out.iterdir()) and not (overwrite or resume):
        raise ValueError(f"--out {path}: already holds files (an earlier run?); pass "
                         "--overwrite to replace them, or choose another directory")  # fmt: skip
    if (reason := _unusable_dir(out)) is not None:
        raise ValueError(f"--out {path}: {reason}")
    return out


def _out_file(path: str | None, overwrite: bool) -> None:
    """An output file, checked before any work: its directory exists or can be made and is
    writable, the path is not a directory, and an existing file needs `overwrite`."""
    if path is None:
        return
    target = Path(path)
    if target.is_dir():
        raise ValueError(f"--out {path}: is a directory, expected a file name")
    if target.exists() and not overwrite:
        raise ValueError(f"--out {path}: exists; pass --overwrite to replace it")
    if (reason := _unusable_dir(target.parent)) is not None:
        raise ValueError(f"--out {path}: {reason}")


#: The reference of the paired differences when `--paired-vs` is not given (if evaluated).
DEFAULT_PAIRED_VS = "greedy"


def _paired_name(requested: str | None, evaluated: list[str]) -> str | None:
    """The `--paired-vs` reference among the `evaluated` names, checked before any work:
    by default `DEFAULT_PAIRED_VS` when evaluated (else none); '' for none; a name that
    will not be evaluated is refused."""
    if requested is None:
        return DEFAULT_PAIRED_VS if DEFAULT_PAIRED_VS in evaluated else None
    if requested and requested not in evaluated:
        raise ValueError(f"--paired-vs: {requested!r} is not among the evaluated schemes "
                         f"({', '.join(evaluated)}); name one of them, or '' for none")  # fmt: skip
    return requested or None


def _reference(results: list, name: str | None):
    """The result of the scheme `name` (None for none)."""
    return next((r for r in results if r.scheme == name), None) if name else None


def _write_json(path: str, config: dict, scenario, results: list, reference=None,
                metric: str = "cost") -> None:  # fmt: skip
    """Results with the config and scenario that made them; with a `reference`, every
    other scheme's entry carries paired_vs, diff_mean, diff_ci95 and paired_metric
    (`metric`, model §7)."""
    from sc3jax.evaluation.evaluate import paired_difference

    entries = {}
    for r in results:
        entries[r.scheme] = r.to_dict()
        if reference is not None and r is not reference:
            entries[r.scheme].update(paired_difference(r, reference, metric).to_dict())
    payload = {"config": config, "scenario": scenario.to_dict(), "results": entries,
               "versions": versions()}  # fmt: skip
    write_atomic(path, json_text(payload))


def _list(values: list[str] | None) -> list[str]:
    """A list option's tokens, each split at commas: ["a,b", "c"] -> ["a", "b", "c"]."""
    return [v.strip() for token in values or [] for v in token.split(",") if v.strip()]


def _scheme_list(values: list[str] | None) -> list[str]:
    """`_list` for scheme names, keeping a family's settings together: "equal,mpc:H=3,S=8"
    -> ["equal", "mpc:H=3,S=8"] (a P=v item without ':' continues the name before it)."""
    names: list[str] = []
    for item in _list(values):
        if "=" in item and ":" not in item and names and ":" in names[-1]:
            names[-1] += "," + item
        else:
            names.append(item)
    return names


def cmd_evaluate(args: argparse.Namespace) -> int:
    import jax

    from sc3jax.evaluation import evaluate, format_table, pooled
    from sc3jax.evaluation.evaluate import check_episodes
    from sc3jax.schemes import get_scheme

    args.schemes = _scheme_list(args.schemes)
    for name in args.schemes:  # fail on unknown names before anything compiles
        get_scheme(name)
    scenario = _scenario(args)
    check_episodes(args.episodes, scenario)
    saved = _saved_agents(args.checkpoint or [], scenario)
    rows = [r for name, seeds in saved.items()
            for r in ([name] if len(seeds) > 1 else []) + [s.name for s in seeds]]  # fmt: skip
    args.paired_vs = _paired_name(args.paired_vs, [*rows, *args.schemes])
    _out_file(args.out, args.overwrite)
    key = jax.random.PRNGKey(args.seed)
    results, start = [], time.perf_counter()
    for name, seeds in saved.items():
        per_seed = [evaluate(scenario, agent, key, episodes=args.episodes) for agent in seeds]
        results += [pooled(name, per_seed), *per_seed] if len(per_seed) > 1 else per_seed
    for name in args.schemes:
        results.append(evaluate(scenario, name, key, episodes=args.episodes))
    elapsed = time.perf_counter() - start
    title = (
        f"B_max = {float(scenario.B_max) / 1e3:g} kHz, {args.episodes} episodes x "
        f"{scenario.horizon} cycles, seed {args.seed}: mean LQR cost per cycle"
    )
    reference = _reference(results, args.paired_vs)
    print(format_table(results, title, reference, args.paired_metric))
    print(f"evaluated {len(results)} schemes in {elapsed:.1f} s")
    if args.out:
        config = {
            "command": "evaluate",
            "schemes": list(args.schemes),
            "checkpoints": list(args.checkpoint or []),
            "episodes": args.episodes,
            "seed": args.seed,
            "scenario_file": args.scenario,
            "system": args.system,
            "scenario_seed": args.scenario_seed,
            "paired_vs": reference.scheme if reference else None,
            "paired_metric": args.paired_metric,
        }
        _write_json(args.out, config, scenario, results, reference, args.paired_metric)
        print(f"wrote {args.out}")
    return 0


def _saved_agents(paths: list[str], scenario: Any) -> dict[str, list]:
    """`--checkpoint DIR`s as named schemes: "drl" (several: "drl1", "drl2", ...), each a
    list of one scheme per agent in the checkpoint (rows `<name>_seed<i>` for a seed
    batch). Each is loaded and checked (hashes, shapes) and must fit the scenario's sizes."""
    from sc3jax.agents import checkpoint

    saved: dict[str, list] = {}
    for i, path in enumerate(paths):
        state, config, trained_on = checkpoint.load(path)
        sizes = (trained_on.num_sensors, trained_on.num_states)
        if sizes != (scenario.num_sensors, scenario.num_states):
            raise ValueError(f"--checkpoint {path}: trained for {sizes[0]} sensors and "
                             f"{sizes[1]} states, the scenario has {scenario.num_sensors} "
                             f"and {scenario.num_states} (give --scenario {path}/scenario.json "
                             "to evaluate on the training scenario)")  # fmt: skip
        name = "drl" if len(paths) == 1 else f"drl{i + 1}"
        if agents.num_agents(state) == 1:  # a batch of one seed: its row is the agent's
            state = agents.select_agent(state, 0)
        saved[name] = list(agents.seed_schemes(state, config, name))
    return saved


def _write_metrics_csv(path: Path, metrics: dict, curve: list[dict]) -> None:
    """One row per seed and record; `eval_cost` is the periodic evaluation's cost of that
    seed where one ran after that record (empty elsewhere)."""
    import csv

    import numpy as np

    names = sorted(metrics)
    arrays = {k: np.asarray(v) for k, v in metrics.items()}
    seeds, updates = arrays[names[0]].shape
    evaluated = {point["records"]: point["eval_cost_seeds"] for point in curve}
    with atomic_target(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["seed", "update", *names, "eval_cost"])
        for i in range(seeds):
            for u in range(updates):
                eval_cost = evaluated[u + 1][i] if u + 1 in evaluated else ""
                writer.writerow([i, u + 1, *(float(arrays[k][i, u]) for k in names), eval_cost])


def _plot_learning_curve(
    path: Path, metrics: dict, baselines: list, algo: str, curve: list[dict]
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    steps = np.asarray(metrics["env_steps"])
    cost = np.asarray(metrics["cost"])
    fig, ax = plt.subplots(figsize=(6, 4))
    for i in range(cost.shape[0]):
        ax.plot(steps[i], cost[i], lw=1.2, label=f"{algo} seed {i} (training rollouts)")
    if curve:
        ax.plot([p["env_steps"] for p in curve], [p["eval_cost"] for p in curve], "k.-",
                lw=1.2, label=f"{algo} evaluation (deterministic, mean over seeds)")  # fmt: skip
    for r in baselines:
        ax.axhline(r.cost_mean, ls="--", lw=0.9, color="gray")
        ax.text(steps.max(), r.cost_mean, f" {r.scheme}", va="center", fontsize=7)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean LQR cost per cycle")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=130)
    plt.close(fig)


def _agent_config(args: argparse.Namespace, scenario: Any = None) -> Any:
    """The config of agent `--algo`: its defaults, `--preset`, then every given field flag.

    --preset left out is filled in with `AgentSpec.default_preset_for(scenario)`: APG's
    depends on the number of sensors (without a scenario, the agent's `default_preset`).
    A flag that is no field of that agent's config is an error naming the flag."""
    _resolve_agent(args)
    spec = agents.get_agent(args.algo)
    if args.preset is None:
        args.preset = spec.default_preset_for(scenario)
    return _config_of(args, spec, args.preset)


def _config_of(args: argparse.Namespace, spec: Any, preset: str) -> Any:
    """Agent `spec`'s config: its defaults, `preset`, then every given field flag."""
    fields = {f.name for f in dataclasses.fields(spec.config_type)}
    given = {k[len(_FIELD_DEST):]: v for k, v in vars(args).items()
             if k.startswith(_FIELD_DEST) and v is not None}  # fmt: skip
    for name in given:
        if name not in fields:
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag}: not a setting of agent {spec.name!r} (--algo); "
                             f"its settings are {sorted(fields)}")  # fmt: skip
    return agents.make_config(spec.name, preset, **given)


def _candidate_configs(args: argparse.Namespace, scenario: Any) -> dict[str, Any]:
    """preset -> config of every agent preset a train run trains (`evaluation.selection`):
    --select's presets, else --preset alone, else `AgentSpec.default_candidates_for`
    (APG from `agents.apg.MANY_SENSORS` sensors on: mpc_residual_floor, then best). The
    field flags apply to each. Leaves --preset set where there is one candidate and
    --select where there are several (what run.json writes out)."""
    _resolve_agent(args)
    spec = agents.get_agent(args.algo)
    if args.select and args.preset is not None:
        raise ValueError("--select: give it or --preset, not both")
    presets = args.select or ([args.preset] if args.preset is not None
                              else list(spec.default_candidates_for(scenario)))  # fmt: skip
    if len(set(presets)) < len(presets):
        raise ValueError(f"--select: name each preset once, got {presets}")
    for preset in presets:
        if preset not in spec.presets:
            raise ValueError(f"--select: agent {spec.name!r} has presets "
                             f"{list(spec.presets)}, got {preset!r}")  # fmt: skip
    configs = {preset: _config_of(args, spec, preset) for preset in presets}
    if len(set(configs.values())) < len(configs):
        raise ValueError(f"--select: presets {presets} give the same config with these "
                         "flags; each candidate must differ")  # fmt: skip
    if len(configs) == 1:
        args.preset, args.select = presets[0], None
    else:
        args.preset, args.select = None, presets
    return configs


#: The run settings `train --resume DIR` reads back (the original command line).
RUN_FILE = "run.json"
#: What a train run writes in --out (removed first by --overwrite, so no old checkpoint
#: or event file is mistaken for the new run's).
TRAIN_OUTPUTS = ("checkpoints", "tensorboard", "wandb", "best", "best.new", "best.old",
                 "checkpoint", "metrics.csv", "learning_curve.png", "evaluation.json",
                 "candidates", "selection.json", RUN_FILE)  # fmt: skip
#: Where a run with several candidate presets trains each (DIR/candidates/PRESET/, a
#: train run's checkpoints/, tensorboard/, best/ and checkpoint/ of its own).
CANDIDATES = "candidates"


def _resolve_agent(args: argparse.Namespace) -> None:
    """Fill in --algo where it was left out (`agents.default_agent_for`; --preset waits
    for the scenario, `_agent_config`)."""
    if hasattr(args, "algo") and args.algo is None:
        args.algo = agents.default_agent_for(args.preset)


#: The agent and preset a train run whose run.json names neither was trained with (the
#: defaults before "apg" became the default agent).
LEGACY_AGENT = ("--algo", "ppo", "--preset", "tuned")


def _resumed_args(args: argparse.Namespace) -> argparse.Namespace:
    """`train --resume DIR`: the run's own command line from DIR/run.json (every setting
    comes from there, so any other flag given beside --resume is refused)."""
    given = [a for a in _without_machine_flags(args.argv) if a.startswith("--")
             and a.split("=")[0] not in ("--resume", "--quiet")]  # fmt: skip
    if given:
        raise ValueError(f"--resume: takes every setting from the run; drop {given[0]}")
    path = Path(args.resume) / RUN_FILE
    try:
        saved = json.loads(path.read_text())
        argv = saved["argv"]
        if not (isinstance(argv, list) and all(isinstance(a, str) for a in argv)):
            raise TypeError
    except FileNotFoundError:
        raise ValueError(f"--resume {args.resume}: no {RUN_FILE} (not a train run)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        raise ValueError(f"--resume {args.resume}: {RUN_FILE} is not a train run file") from None
    if "--algo" not in argv and not any(a.startswith("--algo=") for a in argv):
        argv = [*argv, *LEGACY_AGENT]
    resumed = build_parser().parse_args(argv)
    _resolve_agent(resumed)
    resumed.out, resumed.resume, resumed.argv = args.resume, args.resume, argv
    resumed.quiet = resumed.quiet or args.quiet
    return resumed


def _segment_plan(args: argparse.Namespace) -> Any:
    from sc3jax.evaluation.trainer import SegmentPlan

    for flag, value in (("--checkpoint-every", args.checkpoint_every),
                        ("--eval-episodes", args.eval_episodes)):  # fmt: skip
        if not 0 <= value <= 10**9:
            raise ValueError(f"{flag}: must be an integer in [0, 1e9], got {value}")
    if args.wandb is not None:
        if not args.wandb.strip():
            raise ValueError("--wandb: give a project name")
        import importlib.util

        if importlib.util.find_spec("wandb") is None:
            raise ValueError("--wandb: needs the wandb package (pip install 'sc3jax[wandb]')")
    return SegmentPlan(checkpoint_every=args.checkpoint_every,
                       eval_episodes=args.eval_episodes, eval_seed=args.eval_seed,
                       tensorboard=args.tensorboard, wandb_project=args.wandb)  # fmt: skip


def _fresh_run_dir(args: argparse.Namespace) -> Path:
    """--out, checked (`_out_dir`, by every process before any writes); with --overwrite
    the earlier run's outputs go first (removed and written by process 0)."""
    out = _out_dir(args.out, args.overwrite)
    devices.barrier("train --out checked")
    if not devices.is_primary():
        return out
    for name in TRAIN_OUTPUTS:
        target = out / name
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()
    out.mkdir(parents=True, exist_ok=True)
    # the agent and preset(s) written out, so that a later change of the defaults cannot
    # change what --resume continues
    chosen = ["--select", *args.select] if args.select else ["--preset", args.preset]
    argv = [*_without_machine_flags(args.argv), "--algo", args.algo, *chosen]
    write_atomic(out / RUN_FILE, json_text({"argv": argv, "versions": versions()}))
    return out


def cmd_train(args: argparse.Namespace) -> int:
    import jax

    from sc3jax.agents import checkpoint
    from sc3jax.evaluation import evaluate, format_table, pooled
    from sc3jax.evaluation.evaluate import check_episodes
    from sc3jax.evaluation.trainer import train_in_segments
    from sc3jax.schemes import get_scheme

    _join_processes(args)  # before JAX computes anything
    resume = args.resume is not None
    if resume:
        args = _resumed_args(args)
    args.baselines = _scheme_list(args.baselines)
    for name in args.baselines:
        get_scheme(name)
    if args.seeds < 1:
        raise ValueError(f"--seeds: must be >= 1, got {args.seeds}")
    scenario = _scenario(args)
    configs = _candidate_configs(args, scenario)
    check_episodes(args.episodes, scenario)
    _check_validation(args, scenario, len(configs))
    plan = _segment_plan(args)
    seed_names = [f"drl_seed{i}" for i in range(args.seeds)]
    args.paired_vs = _paired_name(args.paired_vs, ["drl", *seed_names, *args.baselines])
    out = Path(args.out) if resume else _fresh_run_dir(args)
    keys = jax.random.split(jax.random.key(args.seed), args.seeds)
    progress = None if args.quiet else print
    start = time.perf_counter()
    runs = {}
    for preset, candidate in configs.items():
        run_dir = out / CANDIDATES / preset if len(configs) > 1 else out
        if len(configs) > 1 and progress is not None and devices.is_primary():
            print(f"candidate {preset}: training in {run_dir}/")
        runs[preset] = train_in_segments(run_dir, keys, scenario, candidate, plan,
                                         resume=resume, progress=progress)  # fmt: skip
    train_seconds = time.perf_counter() - start
    if not devices.is_primary():
        return 0  # process 0 evaluates the agents and writes the results
    selection = _select(args, out, scenario, configs, runs) if len(configs) > 1 else None
    preset = selection.chosen if selection else args.preset
    config, run = configs[preset], runs[preset]
    states, metrics = run.states, run.metrics
    resumed = f", resumed after {run.resumed_from} records" if resume else ""
    trained = (f"agent(s) of each of {len(configs)} presets, kept {preset}: {config.total_steps}"
               if selection else f"agent(s), {config.total_steps}")  # fmt: skip
    print(f"trained {args.seeds} {args.algo} {trained} steps each, in {train_seconds:.1f} s "
          f"(compile included{resumed})")  # fmt: skip
    checkpoint.save(out / "checkpoint", states, config, scenario)
    _write_metrics_csv(out / "metrics.csv", metrics, run.curve)

    eval_key = jax.random.PRNGKey(args.eval_seed)
    trained = agents.seed_schemes(states, config)
    seeds = [evaluate(scenario, agent, eval_key, episodes=args.episodes) for agent in trained]
    # a prescient bound also starts from the sequences of the agents just trained
    baselines = [evaluate(scenario, _with_agents(n, trained), eval_key, episodes=args.episodes,
                          name=n) for n in args.baselines]  # fmt: skip
    results = [pooled("drl", seeds), *seeds, *baselines]
    _plot_learning_curve(out / "learning_curve.png", metrics, baselines, args.algo, run.curve)
    kept = f"{preset}, kept of {', '.join(configs)}" if selection else preset
    title = (f"{args.algo} ({kept}), B_max = {float(scenario.B_max) / 1e3:g} kHz, "
             f"{args.episodes} evaluation episodes x {scenario.horizon} cycles "
             f"(eval seed {args.eval_seed})")  # fmt: skip
    reference = _reference(results, args.paired_vs)
    print(format_table(results, title, reference, args.paired_metric))
    run_config = {"command": "train", "agent": args.algo,
                  "agent_config": dataclasses.asdict(config), "preset": preset,
                  "selection": selection.to_dict() if selection else None,
                  "validation_seed": args.validation_seed if selection else None,
                  "seeds": args.seeds, "seed": args.seed,
                  "eval_seed": args.eval_seed, "episodes": args.episodes,
                  "train_seconds": train_seconds, "scenario_file": args.scenario,
                  "checkpoint_every": plan.segment_length(agents.spec_of(config).num_records(
                      config)), "eval_episodes": plan.eval_episodes,
                  "best_records": run.best_records, "resumed_from": run.resumed_from,
                  "system": args.system, "scenario_seed": args.scenario_seed,
                  "paired_vs": reference.scheme if reference else None,
                  "paired_metric": args.paired_metric}  # fmt: skip
    _write_json(str(out / "evaluation.json"), run_config, scenario, results, reference,
                args.paired_metric)  # fmt: skip
    best = "best/, " if run.best_records is not None else ""
    trained_in = f"{best}checkpoints/, tensorboard/, "
    if selection:
        trained_in = f"{CANDIDATES}/<preset>/ ({trained_in}checkpoint/), selection.json, "
    print(f"wrote {out}/: checkpoint/, {trained_in}metrics.csv, learning_curve.png, "
          "evaluation.json")  # fmt: skip
    return 0


def _check_validation(args: argparse.Namespace, scenario: Any, candidates: int) -> None:
    """--validation-episodes and --validation-seed (default --eval-seed + 1), checked
    before anything trains: selection needs episodes no reported evaluation uses."""
    from sc3jax.evaluation.evaluate import check_episodes

    if args.validation_seed is None:  # the next seed, the one before at the range's end
        last = args.eval_seed == SEED_RANGE[1]
        args.validation_seed = args.eval_seed - 1 if last else args.eval_seed + 1
    if candidates < 2:
        return
    if args.validation_seed == args.eval_seed:
        raise ValueError(f"--validation-seed: must differ from --eval-seed ({args.eval_seed}); "
                         "the choice would be fitted to the reported episodes")  # fmt: skip
    try:
        check_episodes(args.validation_episodes, scenario)
    except ValueError as err:
        raise ValueError(f"--validation-episodes: {err}") from None


def _select(args: argparse.Namespace, out: Path, scenario: Any, configs: dict[str, Any],
            runs: dict[str, Any]) -> Any:  # fmt: skip
    """Save every candidate's agents in DIR/candidates/PRESET/checkpoint, evaluate them on
    --validation-episodes episodes of --validation-seed and keep one
    (`evaluation.selection`); writes DIR/selection.json and prints the choice."""
    from sc3jax.agents import checkpoint
    from sc3jax.evaluation.selection import select_candidate, validate_candidates

    schemes = {}
    for preset, config in configs.items():
        checkpoint.save(out / CANDIDATES / preset / "checkpoint", runs[preset].states, config,
                        scenario)  # fmt: skip
        schemes[preset] = agents.seed_schemes(runs[preset].states, config)
    key = jax.random.PRNGKey(args.validation_seed)
    selection = select_candidate(validate_candidates(scenario, schemes, key,
                                                     args.validation_episodes))  # fmt: skip
    record = {**selection.to_dict(), "validation_seed": args.validation_seed,
              "validation_episodes": args.validation_episodes, "versions": versions()}  # fmt: skip
    write_atomic(out / "selection.json", json_text(record))
    print(selection.summary_line())
    return selection


def _with_agents(name: str, trained: tuple) -> Any:
    """Scheme `name`; a `prescient` bound gets the trained agents among its starts."""
    from sc3jax.schemes.registry import bind, is_non_causal

    bound = bind(name)
    return bound.replace(params=trained) if is_non_causal(bound) else bound


def _parse_grid(tokens: list[str]) -> dict[str, tuple]:
    """Grid axes from `--grid` tokens: NAME=V1,V2 starts an axis, a token without "=" adds
    values to the axis before it ('B_max=20e3,50e3' and 'B_max=20e3 50e3' agree);
    numbers become floats, other values stay strings."""

    def value(v: str) -> Any:
        try:
            return float(v)
        except ValueError:
            return v

    axes: dict[str, list] = {}
    current = None
    for token in tokens:
        name, sep, values = token.partition("=")
        if sep:
            current = name.strip()
            if not current:
                raise ValueError(f"--grid: expected NAME=V1,V2,..., got {token!r}")
            axes[current] = []
        elif current is None:
            raise ValueError(f"--grid: expected NAME=V1,V2,..., got {token!r}")
        else:
            values = token
        axes[current] += [value(v) for v in _list([values])]
    for name, values in axes.items():
        if not values:
            raise ValueError(f"--grid: axis {name!r} needs at least one value")
    return {name: tuple(values) for name, values in axes.items()}


def _load_grid_file(path: str) -> dict[str, Any]:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise ValueError(f"grid file {path}: not UTF-8 text ({err.reason})") from err
    except OSError as err:
        raise ValueError(f"grid file {path}: cannot read it ({err.strerror})") from err
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"grid file {path}: not valid TOML ({err})") from err
    if not isinstance(data.get("axes"), dict):
        raise ValueError(f"grid file {path}: needs an [axes] table, e.g. B_max = [20e3, 50e3]")
    return data


def cmd_sweep(args: argparse.Namespace) -> int:
    _join_processes(args)  # before JAX computes anything (the grid's scenarios do)
    spec: dict[str, Any] = _load_grid_file(args.grid_file) if args.grid_file else {"axes": {}}
    axes = {k: tuple(v if isinstance(v, list) else [v]) for k, v in spec["axes"].items()}
    axes.update(_parse_grid([t for group in args.grid for t in group]))
    if not axes:
        raise ValueError("--grid: give at least one axis (--grid NAME=V1,V2 or --grid-file)")
    if "scenario_seed" in axes:
        axes["scenario_seed"] = tuple(  # TOML/--grid numbers as seeds; Grid checks the rest
            int(v) if isinstance(v, float) and v.is_integer() else v for v in axes["scenario_seed"]
        )
    overrides = {"B_max": args.b_max} if args.b_max is not None else {}
    if args.scenario:
        _no_sizes_with_a_file(args)
    for name in ("num_sensors", "num_states"):  # sizes of the built-in base scenario
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    grid = sweep.Grid(axes=axes, system=spec.get("system", args.system),
                      scenario_seed=int(spec.get("scenario_seed", args.scenario_seed)),
                      overrides={**spec.get("overrides", {}), **overrides},
                      base_file=args.scenario)  # fmt: skip
    schemes = list(spec.get("schemes", _scheme_list(args.schemes)))
    # one agent config for the whole sweep (it compiles once): the grid's first point's
    config = _agent_config(args, grid.scenario(grid.points()[0])) if "drl" in schemes else None
    _check_agent_axes(grid, config)
    drl = sweep.drl_runner(config, seeds=args.seeds, episodes=args.episodes,
                           train_seed=args.seed) if config else None  # fmt: skip
    if args.chunk_size < 1:
        raise ValueError(f"--chunk-size: must be an integer >= 1, got {args.chunk_size}")
    _out_dir(args.out, overwrite=False, resume=True)  # a sweep resumes its finished chunks
    start = time.perf_counter()
    rows = sweep.run_sweep(grid, schemes, args.out, seed=args.seed, episodes=args.episodes,
                           chunk_size=args.chunk_size, drl=drl)  # fmt: skip
    elapsed = time.perf_counter() - start
    if not devices.is_primary():
        return 0  # process 0 writes the results
    out = Path(args.out)
    sweep.write_csv(rows, out / "results.csv")
    payload = {"config": {"command": "sweep", "grid": grid.to_dict(), "schemes": schemes,
                          "episodes": args.episodes, "seed": args.seed, "seconds": elapsed,
                          "chunk_size": args.chunk_size, "agent": args.algo if drl else None,
                          "agent_config": dataclasses.asdict(config) if drl else None,
                          "seeds": args.seeds if drl else None},
               "scenario": grid.scenario(grid.points()[0]).to_dict(),
               "versions": versions()}  # fmt: skip
    write_atomic(out / "sweep.json", json_text(payload))
    print(f"{len(rows)} rows in {elapsed:.1f} s -> {out / 'results.csv'}")
    return 0


def _join_processes(args: argparse.Namespace) -> None:
    """`jax.distributed.initialize` when --coordinator is given (all three flags or none)."""
    given = [args.coordinator, args.num_processes, args.process_id]
    if given.count(None) == 3:
        return
    if None in given:
        raise ValueError("--coordinator, --num-processes, --process-id: give all three or none")
    initialize_distributed(args.coordinator, args.num_processes, args.process_id)


def _check_agent_axes(grid: Any, config: Any) -> None:
    """Grid axes over agent hyperparameters need `drl` among the schemes, must be traceable
    settings of --algo, and every value must be one the config accepts."""
    from sc3jax.evaluation import sweep

    names = [n for n in grid.axes if n in sweep.agent_axes()]
    if names and config is None:
        raise ValueError(f"--grid {names[0]}: an agent setting; add drl to --schemes")
    for name in names:
        points = [{name: value} for value in grid.axes[name]]
        sweep.point_hyperparameters(points, len(points), 1, config)


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", metavar="FILE", help="scenario JSON (default: paper default)")
    p.add_argument("--b-max", type=float, metavar="HZ", help="override the bandwidth budget")
    p.add_argument(
        "--system",
        default="paper",
        choices=SYSTEMS,
        help="built-in system when no --scenario is given (default: %(default)s)",
    )
    p.add_argument("--scenario-seed", type=int, default=0,
                   help="seed of the sensor positions and P1 of the built-in scenario "
                        "(default: %(default)s)")  # fmt: skip
    p.add_argument(
        "--num-sensors",
        type=int,
        metavar="K",
        help="sensors of the built-in scenario (default: one per state)",
    )
    p.add_argument("--num-states", type=int, metavar="N",
                   help="states of the random system k10 (default: 10)")  # fmt: skip


def _number_or_text(text: str) -> Any:
    """A str-typed config field's value: a number if it parses as one (ent_coef="0.1"), an
    int if it is one (a flag shared by an int field)."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _add_agent_args(p: argparse.ArgumentParser) -> None:
    """--algo, --preset and one flag per field of every registered agent's config."""
    presets = sorted({name for spec in agents.AGENTS.values() for name in spec.presets})
    p.add_argument("--algo", default=None, choices=list(agents.AGENTS),
                   help=f"the agent to train (default: {agents.DEFAULT_AGENT}, the best "
                        "learned allocator; with only --preset paper or tuned: ppo)")  # fmt: skip
    p.add_argument("--preset", default=None, choices=presets,
                   help="named settings of the agent (ppo: paper = the paper's settings "
                        "exactly, tuned = + expected-cost reward, reward scale 0.1, "
                        "observation normalisation; sac/td3: sb3, tuned; apg: default, "
                        "tokens = the sensor-token actor, greedy_residual / "
                        "mpc_residual = tokens correcting greedy's / mpc's allocation, "
                        "mpc_residual_keyed = mpc's planned on the cycle's key, "
                        "mpc_residual_floor = that at learning rate 1e-3, prior floor "
                        "1e-7) (default: the agent's own: ppo, sac, td3 tuned; apg best, from "
                        f"{agents.apg.MANY_SENSORS} sensors on mpc_residual_floor, with best "
                        "trained beside it as for --select)")  # fmt: skip
    group = p.add_argument_group("agent settings (each applies to the agents named)")
    owners: dict[str, list[tuple[str, Any]]] = {}
    for spec in agents.AGENTS.values():
        for field in dataclasses.fields(spec.config_type):
            owners.setdefault(field.name, []).append((spec.name, field.default))
    for name, entries in owners.items():
        # a flag several agents share takes their common type; where their types differ
        # (--ent-coef: PPO's float, SAC's "auto") a number or a word, which the chosen
        # agent's config then checks
        types = {type(default) for _, default in entries}
        shown = ", ".join(f"{agent}: {value!r}" for agent, value in entries)
        flag = "--" + name.replace("_", "-")
        kwargs: dict[str, Any] = {"dest": _FIELD_DEST + name, "default": None,
                                  "help": f"default {shown}"}  # fmt: skip
        if types == {bool}:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif len(types) == 1:
            (kind,) = types
            kwargs["type"] = {int: int, float: float}.get(kind, _number_or_text)
            kwargs["metavar"] = kind.__name__.upper()
        else:
            kwargs["type"], kwargs["metavar"] = _number_or_text, "VALUE"
        group.add_argument(flag, **kwargs)


#: The flags of a run as several processes and the machine's compile cache (not saved in
#: run.json: a run may be resumed with another layout, on another machine).
MACHINE_FLAGS = ("--coordinator", "--num-processes", "--process-id", "--compile-cache")
#: Environment variable with the default of --compile-cache ('none' turns it off).
COMPILE_CACHE_ENV = "SC3JAX_COMPILE_CACHE"


def _add_cache_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--compile-cache",
        metavar="DIR",
        help="keep compiled programs here for later runs ('none': off; default: "
        f"${COMPILE_CACHE_ENV}, else JAX_COMPILATION_CACHE_DIR if set, else "
        "$XDG_CACHE_HOME/sc3jax/jax or ~/.cache/sc3jax/jax)",
    )


def _compile_cache(flag: str | None) -> None:
    """Turn on the persistent compile cache that --compile-cache or its defaults name."""
    choice = flag if flag is not None else os.environ.get(COMPILE_CACHE_ENV) or None
    if choice is None:
        if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
            return  # JAX reads the user's own setting itself
        choice = str(Path(os.environ.get("XDG_CACHE_HOME") or "~/.cache") / "sc3jax" / "jax")
    if choice.strip().lower() != "none":
        configure_compile_cache(choice)


def _add_process_args(p: argparse.ArgumentParser) -> None:
    dist = p.add_argument_group('several processes (jax.distributed; README "Several hosts")')
    dist.add_argument("--coordinator", metavar="HOST:PORT",
                      help="process 0's address, the same in every process")  # fmt: skip
    dist.add_argument("--num-processes", type=int, metavar="N", help="processes in the run")
    dist.add_argument("--process-id", type=int, metavar="I", help="this process, in [0, N)")


def _without_machine_flags(argv: list[str]) -> list[str]:
    """`argv` less the MACHINE_FLAGS and their values."""
    kept, skip = [], False
    for token in argv:
        if skip:
            skip = False
        elif token in MACHINE_FLAGS:
            skip = True
        elif not token.startswith(tuple(f"{flag}=" for flag in MACHINE_FLAGS)):
            kept.append(token)
    return kept


def _add_list_arg(p: argparse.ArgumentParser, flag: str, default: list[str], help: str) -> None:
    p.add_argument(flag, nargs="+", default=default, metavar="NAME",
                   help=f"{help}; commas or spaces (default: {' '.join(default)})")  # fmt: skip


def _add_overwrite_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--overwrite", action="store_true",
                   help="replace what --out already holds (refused otherwise)")  # fmt: skip


def _add_paired_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--paired-vs",
        default=None,
        metavar="NAME",
        help="reference scheme of the paired differences (same draws, 95%% CI), one of the "
        f"evaluated ones; '' for none (default: {DEFAULT_PAIRED_VS} when it is evaluated)",
    )
    p.add_argument(
        "--paired-metric",
        default="cost",
        choices=PAIRED_METRICS,
        help="what the paired differences compare per episode: the sampled cost, or the "
        "conditional cost (the same expectation without the state noise, far less "
        "variance; model §7) (default: %(default)s)",
    )


class OneLineParser(argparse.ArgumentParser):
    """argparse with a one-line error (the usage block is for --help, not for a typo)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The `sc3jax` argument parser (choices and agent flags from the registries)."""
    parser = OneLineParser(
        prog="sc3jax", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--version", action="version",
                        version=f"sc3jax {sc3jax.__version__} (jax {jax.__version__})")  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True)
    schemes = list(scheme_names())

    ev = sub.add_parser("evaluate", help="evaluate allocation schemes on common random draws")
    _add_scenario_args(ev)
    _add_list_arg(ev, "--schemes", schemes, f"registered schemes ({', '.join(schemes)})")
    ev.add_argument("--episodes", type=int, default=1000, help="default: %(default)s")
    ev.add_argument("--seed", type=int, default=0, help="evaluation seed (default: %(default)s)")
    ev.add_argument("--out", metavar="FILE.json", help="write results with config and scenario")
    ev.add_argument("--checkpoint", action="append", metavar="DIR",
                    help="a saved agent (train's DIR/checkpoint or DIR/best; any algorithm) "
                         "evaluated first, on the same draws (repeatable)")  # fmt: skip
    _add_overwrite_arg(ev)
    _add_paired_arg(ev)
    _add_cache_arg(ev)
    ev.set_defaults(func=cmd_evaluate)

    tr = sub.add_parser("train", help="train agents, then evaluate them next to the baselines")
    _add_scenario_args(tr)
    tr.add_argument("--seeds", type=int, default=1,
                    help="agents trained at once, vmapped (default: %(default)s)")  # fmt: skip
    tr.add_argument("--seed", type=int, default=0, help="training seed (default: %(default)s)")
    tr.add_argument("--episodes", type=int, default=1000,
                    help="evaluation episodes (default: %(default)s)")  # fmt: skip
    tr.add_argument("--eval-seed", type=int, default=0, help="default: %(default)s")
    tr.add_argument("--select", nargs="+", metavar="PRESET",
                    help="train each preset of --algo and keep the first unless another "
                         "beats it on validation episodes (paired 95%% CI of the "
                         "conditional cost below 0); "
                         "default with neither this nor --preset: the agent's candidates "
                         f"for the scenario (apg from {agents.apg.MANY_SENSORS} sensors on: "
                         "mpc_residual_floor, best)")  # fmt: skip
    tr.add_argument("--validation-episodes", type=int, default=1000, metavar="E",
                    help="episodes per agent that --select judges on "
                         "(default: %(default)s)")  # fmt: skip
    tr.add_argument("--validation-seed", type=int, default=None, metavar="S",
                    help="their key, never --eval-seed (default: --eval-seed + 1)")  # fmt: skip
    _add_list_arg(tr, "--baselines", schemes, "schemes evaluated beside the agents")
    tr.add_argument("--quiet", action="store_true", help="no progress lines")
    _add_paired_arg(tr)
    tr.add_argument("--out", default="runs/train", metavar="DIR", help="default: %(default)s")
    _add_overwrite_arg(tr)
    tr.add_argument("--resume", metavar="DIR",
                    help="continue the killed or stopped train run in DIR from its last "
                         "saved segment (every setting comes from DIR/run.json)")  # fmt: skip
    tr.add_argument("--checkpoint-every", type=int, default=0, metavar="N",
                    help="records (PPO updates, off-policy logging cycles) per segment: a "
                         "checkpoint and an evaluation after each (default: 0 = a tenth "
                         "of the run)")  # fmt: skip
    tr.add_argument("--eval-episodes", type=int, default=100, metavar="E",
                    help="episodes of the periodic evaluation on fixed draws (eval seed) "
                         "that picks best/ (0: none; default: %(default)s)")  # fmt: skip
    tr.add_argument("--tensorboard", action=argparse.BooleanOptionalAction, default=True,
                    help="TensorBoard event files in DIR/tensorboard (default: on)")  # fmt: skip
    tr.add_argument("--wandb", metavar="PROJECT",
                    help="also log to this Weights & Biases project (files in DIR/wandb; "
                         "WANDB_MODE=offline for no network)")  # fmt: skip
    _add_process_args(tr)
    _add_agent_args(tr)
    _add_cache_arg(tr)
    tr.set_defaults(func=cmd_train)

    sw = sub.add_parser("sweep", help="evaluate (and train) schemes over a scenario grid")
    _add_scenario_args(sw)
    axes = [*sweep.AXES, *sweep.SCENARIO_AXES, *sweep.agent_axes()]
    sw.add_argument("--grid", action="append", nargs="+", default=[], metavar="NAME=V1,V2",
                    help="a grid axis (repeatable; values by commas or spaces); names: "
                         + ", ".join(axes))  # fmt: skip
    sw.add_argument(
        "--grid-file",
        metavar="FILE.toml",
        help="TOML with an [axes] table (and optional schemes, system, overrides)",
    )
    _add_list_arg(sw, "--schemes", schemes, "registered schemes and/or drl")
    sw.add_argument("--episodes", type=int, default=1000, help="default: %(default)s")
    sw.add_argument("--seed", type=int, default=0, help="default: %(default)s")
    sw.add_argument("--chunk-size", type=int, default=8,
                    help="grid points per compiled chunk (default: %(default)s)")  # fmt: skip
    sw.add_argument("--seeds", type=int, default=3,
                    help="drl: agents per grid point (default: %(default)s)")  # fmt: skip
    sw.add_argument("--out", default="runs/sweep", metavar="DIR", help="default: %(default)s")
    _add_process_args(sw)
    _add_agent_args(sw)
    _add_cache_arg(sw)
    sw.set_defaults(func=cmd_sweep)
    return parser


#: Seeds are 64-bit signed integers (jax.random.key's range); the scenario seed seeds
#: NumPy, which takes non-negative ones.
SEED_RANGE = (-(2**63), 2**63 - 1)
_SEED_LOW = {"seed": SEED_RANGE[0], "eval_seed": SEED_RANGE[0],
             "validation_seed": SEED_RANGE[0], "scenario_seed": 0}  # fmt: skip


def seed_range_problem(value: object, low: int = SEED_RANGE[0]) -> str:
    """What is wrong with `value` as a seed ("" when it is an integer in [low, 2**63 - 1]);
    the one wording of the CLI's and the experiment scripts' seed checks."""
    if isinstance(value, int) and low <= value <= SEED_RANGE[1]:
        return ""
    low_text = "-2**63" if low == SEED_RANGE[0] else str(low)
    return f"must be an integer in [{low_text}, 2**63 - 1], got {value}"


def _check_seeds(args: argparse.Namespace) -> None:
    for dest, low in _SEED_LOW.items():
        value = getattr(args, dest, None)
        problem = "" if value is None else seed_range_problem(value, low)
        if problem:
            raise ValueError(f"--{dest.replace('_', '-')}: {problem}")


def main(argv: list[str] | None = None) -> int:
    """Entry point of `sc3jax`; returns the exit status (2 for bad input)."""
    configure_cpu()  # before JAX starts its CPU backend; a user's XLA_FLAGS win
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as done:  # --help (0) or a one-line usage error (2, `OneLineParser`)
        return done.code if isinstance(done.code, int) else 2
    args.argv = list(sys.argv[1:] if argv is None else argv)
    try:
        _check_seeds(args)
        _resolve_agent(args)
        _compile_cache(args.compile_cache)
        return args.func(args)
    except ValueError as err:  # bad input: a clear message, no traceback
        print(f"sc3jax: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
