"""Sweeps: a grid over scenario fields, stacked into one pytree, compiled once.

A `Grid` names axes over scenario fields (`AXES`); every grid point becomes a
validated scenario (on the host, before anything compiles) and the points are
stacked along a leading axis. Each scheme is then evaluated on all points of
a chunk by one vmapped, jitted program, with the grid axis sharded over every
visible device (`sc3jax.devices`: on one host with N devices or, after
`jax.distributed.initialize()`, over several processes or hosts, where every process
runs the same sweep and process 0 reads and writes the files). Finished chunks are
written to disk at once, and a rerun with the same grid resumes, skipping them.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sc3jax import agents, devices
from sc3jax.evaluation.evaluate import (
    check_episodes,
    episode_metrics,
    evaluate_stacked,
    paired_stats,
    paired_verdict,
    summarize,
    summarize_with_costs,
)
from sc3jax.files import atomic_target, versions, write_atomic
from sc3jax.loop.scenario import SYSTEMS, Scenario, make_scenario, paper_scenario, stack
from sc3jax.schemes.registry import (
    FixedScheme,
    bind,
    get_scheme,
    is_non_causal,
    scheme_names,
)

Array = jax.Array


def _set_g0(d: dict, v: float) -> None:
    d["g"] = [float(v), *d["g"][1:]]


def _set_phi00(d: dict, v: float) -> None:
    d["Phi"] = [[float(v), *d["Phi"][0][1:]], *d["Phi"][1:]]


#: Grid axes: name -> function (scenario dict, value) -> None, editing the dict.
AXES: dict[str, Callable[[dict, Any], None]] = {
    "B_max": lambda d, v: d.update(B_max=float(v)),
    "T": lambda d, v: d.update(T=float(v)),
    "p": lambda d, v: d.update(p=[float(v)] * len(d["g"])),
    "p_dbw": lambda d, v: d.update(p=[10 ** (float(v) / 10)] * len(d["g"])),
    "sigma_w2": lambda d, v: d.update(sigma_w2=[float(v)] * len(d["g"])),
    "rho": lambda d, v: d.update(rho=float(v)),
    "g0": _set_g0,
    "Phi00": _set_phi00,
}
#: Axes that choose the built-in scenario rather than edit a field.
SCENARIO_AXES = ("system", "scenario_seed")


def agent_axes() -> tuple[str, ...]:
    """Axes over the agents' traceable hyperparameters (learning_rate, clip, ...): they
    leave the scenario alone and reach `drl_runner`, which trains every value of a chunk
    in one program (`agents.train_many`'s `hyperparameters`)."""
    return tuple(sorted({name for spec in agents.AGENTS.values() for name in spec.traceable}))


def _check_axis_value(name: str, value: Any) -> None:
    """A grid value of the right kind (field axes: real numbers; system: a known system;
    scenario_seed: an integer ≥ 0), else a ValueError naming the axis."""
    if name == "system":
        if value not in SYSTEMS:
            raise ValueError(f"grid axis 'system': unknown system {value!r}; one of {SYSTEMS}")
        return
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"grid axis {name!r}: values must be numbers, got {value!r}")
    if not np.isfinite(value):
        raise ValueError(f"grid axis {name!r}: values must be finite, got {value!r}")
    if name == "scenario_seed" and (value < 0 or value != int(value)):
        raise ValueError(f"grid axis 'scenario_seed': values must be integers >= 0, got {value!r}")


@dataclasses.dataclass(frozen=True)
class Grid:
    """Named axes (ordered) over scenario fields, on top of a built-in scenario.

    `axes` maps an axis name (`AXES` or `SCENARIO_AXES`) to its values;
    `system`, `scenario_seed` and `overrides` define the base scenario
    (`paper_scenario`); `base_file` replaces it with a scenario JSON file.
    """

    axes: dict[str, tuple]
    system: str = "paper"
    scenario_seed: int = 0
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
    base_file: str | None = None

    def __post_init__(self) -> None:
        for name, values in self.axes.items():
            if name not in AXES and name not in SCENARIO_AXES and name not in agent_axes():
                known = sorted([*AXES, *SCENARIO_AXES, *agent_axes()])
                raise ValueError(f"grid axis: unknown axis {name!r}; known axes are {known}")
            if len(values) == 0:
                raise ValueError(f"grid axis {name!r}: needs at least one value")
            for value in values:
                _check_axis_value(name, value)

    def points(self) -> list[dict[str, Any]]:
        names = list(self.axes)
        return [
            dict(zip(names, combo, strict=True)) for combo in itertools.product(*self.axes.values())
        ]

    def scenario(self, point: dict[str, Any]) -> Scenario:
        """The validated scenario of one grid point."""
        if self.base_file:
            base = Scenario.from_json(self.base_file).to_dict()
        else:
            system = point.get("system", self.system)
            seed = int(point.get("scenario_seed", self.scenario_seed))
            base = paper_scenario(scenario_seed=seed, system=system, **self.overrides).to_dict()
        for name, value in point.items():
            if name in AXES:
                AXES[name](base, value)
        return make_scenario(**base)

    def to_dict(self) -> dict[str, Any]:
        return {"axes": {k: list(v) for k, v in self.axes.items()}, "system": self.system,
                "scenario_seed": self.scenario_seed, "overrides": self.overrides,
                "base_file": self.base_file}  # fmt: skip


def _pad(points: list, size: int) -> list:
    """Repeat the last point up to `size`, so every chunk has one shape (one compile)."""
    return points + [points[-1]] * (size - len(points))


def _rows(points: list[dict], scheme: str, summary: dict[str, np.ndarray], seeds: int) -> list:
    rows = []
    for i, point in enumerate(points):
        row = {**point, "scheme": scheme, "seeds": seeds}
        row["cost_mean"] = float(summary["cost"][i])
        row["cost_ci95"] = float(summary["cost_ci95"][i])
        for name in ("state_cost", "input_cost", "throughput", "diverged", "nonfinite",
                     "expected_cost"):  # fmt: skip
            row[name] = float(summary[name][i])
        for k, share in enumerate(summary["bandwidth_share"][i]):
            row[f"share_{k}"] = float(share)
        rows.append(row)
    return rows


def _fingerprint(payload: dict) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def run_sweep(
    grid: Grid,
    schemes: Sequence[str],
    out_dir: str | Path,
    *,
    seed: int = 0,
    episodes: int = 1000,
    chunk_size: int = 8,
    stop_after_chunks: int | None = None,
    progress: bool = True,
    drl: Callable[..., tuple[list[dict], dict[str, np.ndarray]]] | None = None,
    paired_vs: str = "greedy",
) -> list[dict]:
    """Evaluate `schemes` on every grid point; returns rows (one per point and scheme).

    Chunks of `chunk_size` points are evaluated as one sharded program per
    scheme; each finished chunk goes to `out_dir/chunks/` at once, and a rerun
    with the same grid and settings skips finished chunks. `stop_after_chunks`
    stops early (to test resuming). Every row of a scheme gets its paired difference to
    `paired_vs` on the same draws (`paired_vs`, `diff_mean`, `diff_ci95`, `verdict`;
    when that scheme is evaluated). `drl(points, scenarios, key, bounds) -> (rows, costs)`
    trains and evaluates agents on a chunk when "drl" or another of its learners' row
    names (`drl.names`) is among the schemes (listed, they place their rows); it also
    evaluates the `prescient` bounds among the schemes (`bounds`, names), with the trained
    agents among their starts, so that no agent of the sweep beats the bound's optimiser
    on its objective. A scheme among a bound's registered starts (greedy, mpc) takes its rows
    from the episodes it played while the bound planned (the same keys, the evaluator's own
    episode mechanism), so it is not evaluated twice.

    In several processes (after `jax.distributed.initialize`) every process calls this with
    the same arguments; process 0 reads and writes the chunks and returns every row, the
    others return the rows of the chunks computed in this call.
    """
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size: must be an integer >= 1, got {chunk_size!r}")
    learned = {"drl", *getattr(drl, "names", ())}  # row names of the drl hook's agents
    for name in schemes:
        if name not in learned:
            get_scheme(name)
    if "drl" in schemes and drl is None:
        raise ValueError("schemes: 'drl' needs a trainer (use sc3jax.evaluation.sweep.drl_runner)")
    trains = drl is not None and any(name in learned for name in schemes)
    bounds = [n for n in schemes if trains and n not in learned and _is_bound(n)]
    points = grid.points()
    scenarios = [grid.scenario(p) for p in points]  # validates every point before compiling
    check_episodes(episodes, scenarios[0], points=min(chunk_size, len(points)))
    out_dir = Path(out_dir)
    chunk_dir = out_dir / "chunks"
    chunk_dir.mkdir(parents=True, exist_ok=True)
    mesh = devices.batch_mesh()
    chunk_size = devices.padded_size(chunk_size, mesh)  # divides over the devices
    payload = {"grid": grid.to_dict(), "schemes": list(schemes), "seed": seed,
               "episodes": episodes, "chunk_size": chunk_size,
               "drl": getattr(drl, "settings", None)}  # fmt: skip
    family_settings = {n: s for n in schemes
                       if n not in learned and (s := scheme_settings(n)) is not None}  # fmt: skip
    if family_settings:  # a family's defaults (e.g. prescient's descents) change its rows
        payload["family_settings"] = family_settings
    fingerprint = _fingerprint(payload)
    key = jax.random.PRNGKey(seed)
    num_chunks = math.ceil(len(points) / chunk_size)
    rows: list[dict] = []
    iterator = range(num_chunks)
    if progress and devices.is_primary():
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="sweep chunks", unit="chunk")
    done_now = 0
    for c in iterator:
        path = chunk_dir / f"chunk_{c:04d}.json"
        saved = read_chunk(path, fingerprint) if devices.is_primary() else None
        if devices.primary_says(saved is not None):  # every process skips it, or none
            rows += saved or []
            continue
        if stop_after_chunks is not None and done_now >= stop_after_chunks:
            break
        chunk_points = points[c * chunk_size : (c + 1) * chunk_size]
        chunk_scn = scenarios[c * chunk_size : (c + 1) * chunk_size]
        padded = _pad(chunk_scn, chunk_size)
        stacked = devices.shard_leading(stack(padded), mesh)  # the grid axis over the devices
        chunk_rows, costs = [], {}
        if drl is not None:
            drl_rows, drl_costs = drl(chunk_points, stacked, key, bounds)
            chunk_rows += drl_rows
            costs.update(drl_costs)
        for name in [n for n in schemes if n not in learned and _is_bound(n) and n not in bounds]:
            summary, starts = devices.to_host(
                evaluate_stacked(stacked, name, key, episodes, with_starts=True, mesh=mesh)
            )
            for scheme, scheme_summary in {name: summary, **starts}.items():
                chunk_rows += _rows(chunk_points, scheme, scheme_summary, seeds=1)
                costs[scheme] = scheme_summary["episode_cost"]
        for name in schemes:
            if name in learned or name in costs:
                continue  # trained by drl, or a bound or a bound's start (its own episodes)
            summary = devices.to_host(evaluate_stacked(stacked, name, key, episodes, mesh=mesh))
            chunk_rows += _rows(chunk_points, name, summary, seeds=1)
            costs[name] = summary["episode_cost"]
        chunk_rows = in_scheme_order(chunk_rows, schemes)
        _add_paired(chunk_rows, costs, paired_vs)
        if devices.is_primary():
            write_chunk(path, fingerprint, chunk_rows)
        rows += chunk_rows
        done_now += 1
    return rows


def _rows_hash(rows: list[dict]) -> str:
    return hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest()


def write_chunk(path: Path, fingerprint: str, rows: list[dict]) -> None:
    """A finished chunk, atomically (a killed run never leaves a half-written one), with the
    settings' fingerprint, a SHA-256 of its rows and the versions that computed them."""
    payload = {"fingerprint": fingerprint, "rows": rows, "sha256": _rows_hash(rows),
               "versions": versions()}  # fmt: skip
    write_atomic(path, json.dumps(payload))


def read_chunk(path: Path, fingerprint: str) -> list[dict] | None:
    """The rows of a finished chunk, or None to recompute it: missing, of other settings, or
    not trustworthy (unreadable, malformed, rows that do not match their hash, written by
    other versions); the last with a warning naming the file."""
    if not path.exists():
        return None
    try:
        saved = json.loads(path.read_text(encoding="utf-8"))
        rows = saved["rows"]
        ok = saved["sha256"] == _rows_hash(rows)
        same_versions = saved["versions"] == versions()
    except (OSError, ValueError, KeyError, TypeError) as err:
        warnings.warn(f"sweep chunk {path}: unreadable or malformed ({err!r}); recomputing it",
                      stacklevel=2)  # fmt: skip
        return None
    if saved.get("fingerprint") != fingerprint:
        return None  # another sweep's settings: recomputed in place
    if not ok or not same_versions:
        why = "its rows do not match their hash" if not ok else "written by other versions"
        warnings.warn(f"sweep chunk {path}: {why}; recomputing it", stacklevel=2)
        return None
    return rows


def in_scheme_order(rows: list[dict], schemes: Sequence[str]) -> list[dict]:
    """Rows in the order of `schemes` (a trainer's rows, e.g. drl_seed<i>, where "drl" is),
    without the rows of a bound's start schemes that are not among `schemes`."""
    registered = set(scheme_names())
    kept = [r for r in rows if r["scheme"] in schemes or r["scheme"] not in registered]
    drl_at = list(schemes).index("drl") if "drl" in schemes else len(schemes)
    position = {name: i for i, name in enumerate(schemes)}
    return sorted(kept, key=lambda r: position.get(r["scheme"], drl_at))


def _add_paired(rows: list[dict], costs: dict[str, np.ndarray], reference: str) -> None:
    """Paired difference to `reference` (same points, same draws) on each row of a scheme
    whose per-episode costs (points, episodes) are in `costs`; rows in chunk point order."""
    if reference not in costs:
        return
    index: dict[str, int] = {}
    for row in rows:
        name = row["scheme"]
        i = index[name] = index.get(name, -1) + 1
        if name not in costs:
            continue
        mean, ci, _ = paired_stats(costs[name][i], costs[reference][i])
        row.update(paired_vs=reference, diff_mean=mean, diff_ci95=ci,
                   verdict=paired_verdict(mean, ci))  # fmt: skip


def scheme_settings(name: str) -> dict | None:
    """The settings of a family member (`mpc`, `prescient`: dataclasses), else None."""
    if name == "drl":
        return None
    factory = bind(name).factory
    target = factory.scheme if isinstance(factory, FixedScheme) else factory
    return dataclasses.asdict(target) if dataclasses.is_dataclass(target) else None


def _is_bound(name: str) -> bool:
    """Whether scheme `name` is a non-causal bound (plans per episode, e.g. prescient)."""
    return name != "drl" and is_non_causal(bind(name))


def write_csv(rows: list[dict], path: str | Path) -> None:
    """Rows as CSV (columns: grid axes, scheme, seeds, metrics, per-sensor shares), written
    atomically. No `nan`/`inf` tokens: a field that does not apply (None, or absent in a
    row) is empty, and a non-finite number is written empty too and named in the row's
    `nonfinite_fields` column (a numerical failure, reported as such)."""
    import csv

    rows = [_csv_row(row) for row in rows]
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    if "nonfinite_fields" in columns:  # last, after every metric
        columns = [c for c in columns if c != "nonfinite_fields"] + ["nonfinite_fields"]
    with atomic_target(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)


def _csv_row(row: dict) -> dict:
    bad = [k for k, v in row.items() if isinstance(v, float) and not math.isfinite(v)]
    out = {k: ("" if v is None or k in bad else v) for k, v in row.items()}
    if bad:
        out["nonfinite_fields"] = " ".join(bad)
    return out


def _pool_seeds(metrics: dict[str, Array]) -> dict[str, Array]:
    """Per-episode metrics of (seeds, E) agents at one point → (E,) averaged over the seeds
    on the same draws; an episode is finite only if it is for every seed."""
    pooled = {k: jnp.mean(v.astype(jnp.float32), axis=0) for k, v in metrics.items()}
    pooled["finite"] = jnp.all(metrics["finite"], axis=0)
    return pooled


@functools.partial(jax.jit, static_argnames=("learners", "episodes", "bounds", "mesh"))
def _train_and_evaluate(keys, scenarios, eval_key, hyperparameters, learners, episodes,
                        bounds=(), mesh=None):  # fmt: skip
    """`_point_results` at every point of the chunk (keys and hyperparameters (points,
    seeds), scenarios (points,)), in one program; on `mesh` each device takes its own block
    of points, and a block of one point runs unbatched (`devices.map_blocks`)."""

    def point(point_keys, scenario, key, point_hyperparameters):
        return _point_results(point_keys, scenario, key, point_hyperparameters, learners,
                              episodes, bounds)  # fmt: skip

    return devices.map_stack(point, in_axes=(0, 0, None, 0), mesh=mesh)(
        keys, scenarios, eval_key, hyperparameters
    )


def _point_results(keys, scenario, eval_key, hyperparameters, learners, episodes, bounds):
    """At one point: train the (seeds,) agents of every (name, config) of `learners`,
    evaluate each (per-seed summaries, and the seed-pooled summary with per-episode costs),
    and the `bounds` with every trained agent among their starts."""
    per_seed, pooled, trained = {}, {}, []
    for name, config in learners:
        states, _ = agents.train_many(keys, scenario, config,
                                      hyperparameters=hyperparameters[name])  # fmt: skip

        def metrics_of(state, config=config):
            return episode_metrics(scenario, agents.agent_scheme(state, config), eval_key,
                                   episodes)  # fmt: skip

        metrics = devices.map_leading(metrics_of)(states)
        per_seed[name] = jax.vmap(summarize)(metrics)
        by_episode = _pool_seeds(metrics)
        pooled[name] = summarize_with_costs(by_episode)
        trained += [agents.as_scheme(jax.tree.map(lambda a, i=i: a[i], states), config,
                                     f"{name}_seed{i}") for i in range(keys.shape[0])]  # fmt: skip
    agent_names = {agent.name for agent in trained}  # the agents have their own rows
    bound_summaries = {}
    for bound_name in bounds:
        bound = bind(bound_name).replace(params=tuple(trained))
        metrics, starts = episode_metrics(scenario, bound, eval_key, episodes, with_starts=True)
        others = {n: summarize_with_costs(m) for n, m in starts.items() if n not in agent_names}
        bound_summaries[bound_name] = (summarize_with_costs(metrics), others)
    return per_seed, pooled, bound_summaries


def point_hyperparameters(
    points: list[dict], size: int, seeds: int, config: Any
) -> dict[str, np.ndarray]:
    """The agent axes of a chunk's points as `train_many` hyperparameters: one value per
    agent (points padded to `size` like the scenarios, each repeated `seeds` times); each
    value checked by the config first (a ValueError naming the field)."""
    spec = agents.spec_of(config)
    names = [n for n in points[0] if n in agent_axes()]
    for name in names:
        if name not in spec.traceable:
            raise ValueError(f"grid axis {name!r}: not a traceable setting of agent "
                             f"{spec.name!r}; those are {list(spec.traceable)}")  # fmt: skip
    values = {n: [float(p[n]) for p in _pad(points, size)] for n in names}
    for name, column in values.items():
        for value in column:
            dataclasses.replace(config, **{name: value})
    return {n: np.repeat(np.asarray(column, np.float32), seeds) for n, column in values.items()}


def drl_runner(
    config: Any,
    seeds: int = 3,
    episodes: int = 1000,
    train_seed: int = 0,
    name: str = "drl",
    also: Mapping[str, Any] | None = None,
):
    """The `drl` hook of `run_sweep`: trains `seeds` agents of `config` (any registered
    agent's config) per grid point (one vmapped program over points × seeds), evaluates
    each with the deterministic actor on the evaluation draws of the baselines, and
    returns rows `name` (per-episode costs averaged over seeds, CI over episodes) and
    `<name>_seed<i>`, and the rows of the `bounds` and of their registered start schemes.
    For PPO, `config.action` picks the action type (e.g. name="scheduling" with
    action="scheduling").

    `also` ({row name: config}) trains further learned allocators in the same program,
    on the same keys and draws, with rows of their own (e.g. the paper's PPO as "drl" and
    the default agent as "apg"); every trained agent is among the bounds' starts. Agent
    grid axes must then be traceable settings of every config."""
    learners = ((name, config), *(also or {}).items())
    if len({n for n, _ in learners}) != len(learners):
        raise ValueError(f"drl_runner: row names must differ, got {[n for n, _ in learners]}")

    def run(
        points: list[dict], stacked: Scenario, key: Array, bounds: Sequence[str] = ()
    ) -> tuple[list[dict], dict[str, np.ndarray]]:
        P = stacked.Phi.shape[0]
        seed_keys = jax.random.split(jax.random.key(train_seed), seeds)
        keys = jnp.broadcast_to(seed_keys, (P, seeds))  # the same seeds at every point
        hyperparameters = {n: {k: v.reshape(P, seeds) for k, v in
                               point_hyperparameters(points, P, seeds, c).items()}
                           for n, c in learners}  # fmt: skip
        per_seed, pooled, bound_summaries = devices.to_host(_train_and_evaluate(
            keys, stacked, key, hyperparameters, learners, episodes, tuple(bounds),
            devices.batch_mesh(),
        ))  # fmt: skip
        rows, costs = [], {}
        for learner, _ in learners:
            rows += _rows(points, learner, {k: v[: len(points)] for k, v in
                                            pooled[learner].items()}, seeds)  # fmt: skip
            for i in range(seeds):
                sub = {k: v[: len(points), i] for k, v in per_seed[learner].items()}
                rows += _rows(points, f"{learner}_seed{i}", sub, seeds=1)
            costs[learner] = pooled[learner]["episode_cost"]
        for bound, (summary, starts) in bound_summaries.items():
            for scheme, scheme_summary in {bound: summary, **starts}.items():
                if scheme not in costs:
                    rows += _rows(points, scheme, scheme_summary, seeds=1)
                    costs[scheme] = scheme_summary["episode_cost"]
        return rows, costs

    # Part of run_sweep's chunk fingerprint: chunks of another agent config are not reused.
    run.settings = {"config": dataclasses.asdict(config), "seeds": seeds, "episodes": episodes,
                    "train_seed": train_seed, "name": name}  # fmt: skip
    if not isinstance(config, agents.PPOConfig):  # PPO's fingerprint predates the agent tag
        run.settings["agent"] = agents.spec_of(config).name
    run.names = tuple(n for n, _ in learners)  # `run_sweep` schemes that name these rows
    if also:
        run.settings["also"] = {
            n: {"agent": agents.spec_of(c).name, "config": dataclasses.asdict(c)}
            for n, c in also.items()
        }
    return run
