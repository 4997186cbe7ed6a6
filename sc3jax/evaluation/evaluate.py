"""Evaluation of allocation schemes with common random numbers (model §1.10, §1.13, §7).

Every episode runs the full horizon (no early termination); an episode counts
as *diverged* if the early-termination rule (c_t > cost_threshold for
`unstable_steps` consecutive cycles) was met at some point. Episode keys are
derived from the evaluation key alone, so every scheme evaluated with the same
key sees the same initial states, channel draws and noises. Per-cycle costs
that are not finite (float32 overflow in a runaway loop) are counted in
`nonfinite` and never averaged in. `evaluate(..., split_episodes=True)` splits the
episodes over this process's devices (both CPU cores after `configure_cpu(devices=2)`):
the same episodes, but a planner's per-episode costs can then differ from a one-device
run by float rounding (XLA vectorises over another batch size; greedy at 100 kHz: ≤ 0.4 %
per episode, the mean to 4e-5).

One compiled evaluation serves every scheme: a registered name, a `Scheme`
function, or a `BoundScheme` (a trained agent from `sc3jax.agents.as_scheme`,
whose parameters are traced arguments, so agents of one config share one
compilation). This module imports no agent.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from sc3jax import devices
from sc3jax.loop.env import EnvState
from sc3jax.loop.reward import conditional_cost
from sc3jax.loop.scenario import Scenario
from sc3jax.schemes.episode import run_episode
from sc3jax.schemes.registry import BoundScheme, Scheme, bind, episode_scheme, is_non_causal

Array = jax.Array

#: Keys of one scheme's entry in the JSON results (CLI `--out`).
RESULT_KEYS = (
    "cost_mean",
    "cost_ci95",
    "state_cost",
    "input_cost",
    "throughput",
    "bandwidth_share",
    "diverged",
)


def rollout(key: Array, scenario: Scenario, scheme: Scheme) -> dict[str, Array]:
    """One full-horizon episode (`schemes.episode.run_episode`); per-episode means of the
    model §1.8 metrics (`episode_means`)."""
    return episode_means(*run_episode(key, scenario, scheme), scenario)


def episode_means(state: EnvState, info: dict[str, Array], scenario: Scenario) -> dict:
    """Per-episode metrics of one `run_episode` output (final state, per-cycle info).

    Returns per-cycle means over the episode of cost, state_cost, input_cost,
    throughput (total bits per cycle, Σ_k D_k), bandwidth_share (K,) = B_k/B_max,
    expected_cost (tr(M P_t)), conditional_cost (the cost with its state noise averaged
    out, `loop.reward.conditional_cost`), plus `diverged` and `finite` flags (finite:
    both costs finite in every cycle).
    """
    per_cycle = {name: info[name] for name in ("cost", "state_cost", "input_cost", "expected_cost")}
    per_cycle["throughput"] = jnp.sum(info["throughput"], axis=-1)
    per_cycle["bandwidth_share"] = info["bandwidth"] / scenario.B_max
    means = jax.tree.map(lambda a: jnp.mean(a, axis=0), per_cycle)
    means["conditional_cost"] = conditional_cost(state, info["expected_cost"], scenario)
    finite = jnp.all(jnp.isfinite(per_cycle["cost"])) & jnp.isfinite(means["conditional_cost"])
    return {**means, "diverged": state.diverged | ~finite, "finite": finite}


def episode_metrics(
    scenario: Scenario,
    scheme: Scheme | BoundScheme,
    key: Array,
    episodes: int,
    with_starts: bool = False,
    spread: bool = False,
) -> dict | tuple[dict, dict[str, dict]]:
    """Per-episode metrics of `episodes` episodes, vmapped (pure; jit/vmap over scenarios).

    A non-causal `BoundScheme` (the `prescient` bound) makes its scheme from each episode's
    key (`schemes.registry.episode_scheme`); every other scheme is the same in all episodes.
    With `with_starts`, returns (metrics, {start scheme name: its metrics}): the episodes a
    non-causal bound's start schemes played while it planned, which are these schemes' own
    evaluation on the same keys (none for a causal scheme). With `spread` (under jit, not
    under a vmap over scenarios), the episodes are split over this process's devices
    (`devices.spread_locally`): the same keys, so the same episodes, on every core.
    """
    bound = bind(scheme)
    keys = jax.random.split(key, episodes)
    if spread:
        keys = devices.spread_locally(keys)

    def one(k: Array) -> tuple[dict, dict[str, dict]]:
        played, starts = episode_scheme(bound, k, scenario)
        means = {name: episode_means(*run, scenario) for name, run in starts.items()}
        return rollout(k, scenario, played), means

    metrics, starts = devices.first(jax.vmap(one)(keys), episodes)
    return (metrics, starts) if with_starts else metrics


def summarize(metrics: dict[str, Array]) -> dict[str, Array]:
    """Mean over finite episodes with a 95% normal CI on the per-cycle cost (pure)."""
    finite = metrics["finite"]
    n = jnp.maximum(jnp.sum(finite), 1)

    def mean(a: Array) -> Array:
        mask = finite.reshape(finite.shape + (1,) * (a.ndim - 1))
        return jnp.sum(jnp.where(mask, a, 0.0), axis=0) / n

    cost = metrics["cost"]
    var = jnp.sum(jnp.where(finite, (cost - mean(cost)) ** 2, 0.0)) / jnp.maximum(n - 1, 1)
    names = ("cost", "state_cost", "input_cost", "throughput", "bandwidth_share", "expected_cost",
             "conditional_cost")  # fmt: skip
    out = {name: mean(metrics[name]) for name in names}
    out["cost_ci95"] = 1.96 * jnp.sqrt(var / n)
    out["diverged"] = jnp.mean(metrics["diverged"].astype(cost.dtype))
    out["nonfinite"] = jnp.mean((~finite).astype(cost.dtype))
    return out


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """One scheme's evaluation (host floats); `episode_cost` keeps the per-episode means,
    `episode_conditional_cost` the per-episode conditional costs (model §7; NaN in a record
    written before they were kept)."""

    scheme: str
    cost_mean: float
    cost_ci95: float
    state_cost: float
    input_cost: float
    throughput: float  # bits per cycle, summed over sensors
    bandwidth_share: list[float]
    diverged: float  # fraction of episodes
    nonfinite: float  # fraction of episodes with a non-finite cost (excluded from means)
    expected_cost: float  # mean tr(M P_t)
    conditional_cost: float  # mean of the conditional cost (`loop.reward.conditional_cost`)
    episodes: int
    episode_cost: np.ndarray = dataclasses.field(repr=False, compare=False)
    episode_conditional_cost: np.ndarray = dataclasses.field(repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in RESULT_KEYS}
        d.update(nonfinite=self.nonfinite, expected_cost=self.expected_cost,
                 conditional_cost=self.conditional_cost, episodes=self.episodes)  # fmt: skip
        return d

    def to_record(self) -> dict[str, Any]:
        """`to_dict` with the scheme and the per-episode costs (a JSON record that
        `from_record` reads back, e.g. to pair a later evaluation against it)."""
        return {**self.to_dict(), "scheme": self.scheme, "episode_cost": self.episode_cost.tolist(),
                "episode_conditional_cost": self.episode_conditional_cost.tolist(),
                "episode_cost_dtype": str(self.episode_cost.dtype)}  # fmt: skip

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> EvalResult:
        """The result that `to_record` wrote (a KeyError names a missing field). A record
        written before the conditional costs were kept reads back with NaN for them."""
        optional = ("conditional_cost", "episode_conditional_cost")
        fields = {f.name: record[f.name] for f in dataclasses.fields(cls)
                  if f.name not in optional}  # fmt: skip
        dtype = np.dtype(record["episode_cost_dtype"])
        costs = np.asarray(fields.pop("episode_cost"), dtype)
        unrecorded = np.full(costs.shape, np.nan)
        conditional = np.asarray(record.get("episode_conditional_cost", unrecorded), dtype)
        if conditional.shape != costs.shape:
            raise ValueError(f"record of {record['scheme']!r}: {conditional.size} conditional "
                             f"costs for {costs.size} episodes")  # fmt: skip
        return cls(
            **fields,
            conditional_cost=record.get("conditional_cost", float("nan")),
            episode_cost=costs,
            episode_conditional_cost=conditional,
        )


def _summary_and_costs(scenario: Scenario, bound: BoundScheme, key: Array, episodes: int,
                       spread: bool = False):  # fmt: skip
    metrics = episode_metrics(scenario, bound, key, episodes, spread=spread)
    return summarize_with_costs(metrics), metrics["cost"]


def summarize_with_costs(metrics: dict[str, Array]) -> dict[str, Array]:
    """`summarize` and the per-episode costs and conditional costs for pairing
    (`masked_episode_cost`)."""
    conditional = masked_episode_cost(metrics, "conditional_cost")
    return {**summarize(metrics), "episode_cost": masked_episode_cost(metrics),
            "episode_conditional_cost": conditional}  # fmt: skip


def _summary(scenario: Scenario, bound: BoundScheme, key: Array, episodes: int,
             spread: bool = False):  # fmt: skip
    metrics, starts = episode_metrics(scenario, bound, key, episodes, with_starts=True,
                                      spread=spread)  # fmt: skip
    return summarize_with_costs(metrics), {n: summarize_with_costs(m) for n, m in starts.items()}


def masked_episode_cost(metrics: dict[str, Array], name: str = "cost") -> Array:
    """Per-episode mean cost (or another per-episode metric `name`), NaN for an episode
    that is not finite (for pairing)."""
    return jnp.where(metrics["finite"], metrics[name], jnp.nan)


def _unlabelled(bound: BoundScheme) -> BoundScheme:
    """`bound` without its label: the name is a static field of the pytree, so each label
    (drl_seed0, drl_seed1, ...) would otherwise compile the evaluation again."""
    return bound.replace(name="")


@functools.partial(
    jax.jit, static_argnames=("episodes", "stacked", "with_starts", "spread", "mesh")
)
def _evaluate_jit(scenario: Scenario, bound: BoundScheme, key: Array, episodes: int,
                  stacked: bool, with_starts: bool = False, spread: bool = False,
                  mesh: Mesh | None = None):  # fmt: skip
    """The one compiled evaluation: (summary, per-episode costs) of one scenario; with
    `with_starts`, (summary with costs, {start: summary with costs}) of one scenario; when
    `stacked`, the latter on every scenario of a leading axis (same draws at each; on
    `mesh`, each device its own block); with `spread` (unstacked), the episodes split over
    this process's devices."""
    if stacked:  # a stack, or a device's block, of one runs unbatched (`devices.map_leading`)
        per_scenario = devices.map_stack(functools.partial(_summary, episodes=episodes),
                                         in_axes=(0, None, None), mesh=mesh)  # fmt: skip
        return per_scenario(scenario, bound, key)
    if with_starts:
        return _summary(scenario, bound, key, episodes, spread=spread)
    return _summary_and_costs(scenario, bound, key, episodes, spread=spread)


def check_episodes(episodes: int, scenario: Scenario | None = None, points: int = 1) -> None:
    """`episodes` must be an int >= 2 (a CI needs two), and, given the scenario, its
    per-cycle arrays must fit in memory (`evaluation_bytes` of a scenario or a stack, times
    `points` copies held at once, e.g. a sweep's chunk, against the machine's physical
    memory); raises a `ValueError` naming it and the estimate."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 2:
        raise ValueError(f"episodes: must be an integer >= 2, got {episodes!r}")
    if scenario is None:
        return
    need, have = evaluation_bytes(scenario, episodes) * points, physical_memory()
    points *= evaluated_points(scenario)
    if have and need > have:
        raise ValueError(f"episodes: {episodes} episodes x {scenario.horizon} cycles"
                         f"{f' x {points} points' if points > 1 else ''} need about "
                         f"{need / 2**30:.3g} GiB, more than this machine's "
                         f"{have / 2**30:.3g} GiB; evaluate fewer episodes")  # fmt: skip


def evaluated_points(scenario: Scenario) -> int:
    """How many scenarios a (possibly stacked) scenario holds: its leading axes."""
    return int(np.prod(scenario.Phi.shape[:-2], dtype=np.int64))


def evaluation_bytes(scenario: Scenario, episodes: int) -> int:
    """A lower estimate of the memory one evaluation holds: every episode's per-cycle
    record (`run_episode`: about 12 scalars and 4 K-vectors per cycle) and its state (x,
    x̂, P), in the scenario's dtype, times the scenarios of a stack. An estimate for
    refusing requests that cannot fit, not a measurement."""
    K, n = scenario.C.shape[-2], scenario.Phi.shape[-1]
    per_cycle = 12 + 4 * K
    per_episode = per_cycle * scenario.horizon + 2 * n + n * n
    return (int(episodes) * per_episode * evaluated_points(scenario)
            * np.dtype(scenario.Phi.dtype).itemsize)  # fmt: skip


def physical_memory() -> int:
    """Bytes of physical memory of this machine (0 where the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


def _result(name: str, summary: dict, episode_cost: Array, episodes: int) -> EvalResult:
    summary = jax.device_get(summary)
    return EvalResult(
        scheme=name,
        cost_mean=float(summary["cost"]),
        cost_ci95=float(summary["cost_ci95"]),
        state_cost=float(summary["state_cost"]),
        input_cost=float(summary["input_cost"]),
        throughput=float(summary["throughput"]),
        bandwidth_share=[float(b) for b in summary["bandwidth_share"]],
        diverged=float(summary["diverged"]),
        nonfinite=float(summary["nonfinite"]),
        expected_cost=float(summary["expected_cost"]),
        conditional_cost=float(summary["conditional_cost"]),
        episodes=episodes,
        episode_cost=np.asarray(episode_cost),
        episode_conditional_cost=np.asarray(summary["episode_conditional_cost"]),
    )


def evaluate(
    scenario: Scenario,
    scheme: str | Scheme | BoundScheme,
    key: Array,
    episodes: int = 1000,
    name: str = "",
    split_episodes: bool = False,
) -> EvalResult:
    """Evaluate one scheme over `episodes` full-horizon episodes on common random numbers.

    Args:
      scenario: an unbatched scenario.
      scheme: a registered name, a `Scheme` function, or a `BoundScheme` (e.g. a trained
        agent, `sc3jax.agents.as_scheme(state, config)`).
      key: evaluation key; the same key gives every scheme the same random draws.
      episodes: number of episodes (>= 2).
      name: label of the result (default: the scheme's name).
      split_episodes: split the episodes over this process's devices (e.g. both CPU cores
        after `configure_cpu(devices=2)`; the same episodes, a planner's costs equal to
        float rounding). Off by default: a run's numbers then do not depend on how many
        devices each process has (2 processes of 1 device write what 1 of 2 writes).

    Returns:
      An `EvalResult` (means over finite episodes, 95% CI, diverged fraction, ...).
    """
    check_episodes(episodes, scenario)
    bound = bind(scheme, name)
    summary, episode_cost = _evaluate_jit(scenario, _unlabelled(bound), key, episodes, False,
                                          spread=split_episodes)  # fmt: skip
    return _result(bound.name, summary, episode_cost, episodes)


def evaluate_many(
    scenario: Scenario,
    schemes: Sequence[str | Scheme | BoundScheme],
    key: Array,
    episodes: int = 1000,
    split_episodes: bool = False,
) -> dict[str, EvalResult]:
    """`evaluate` of several schemes on the same episodes, each computed once: a non-causal
    bound first, and a scheme it starts from (prescient's greedy and mpc) taken from the
    episodes that start played while the bound planned, its own evaluation on the same keys
    (as in a sweep), so a planner is not run twice.

    Args:
      scenario: an unbatched scenario.
      schemes: registered names, `Scheme` functions or `BoundScheme`s.
      key: evaluation key (the same draws for every scheme).
      episodes: number of episodes (>= 2).
      split_episodes: as in `evaluate`.

    Returns:
      {scheme name: its `EvalResult`}, in the order of `schemes`.
    """
    check_episodes(episodes, scenario)
    requested = [bind(scheme) for scheme in schemes]
    results: dict[str, EvalResult] = {}
    for entry in sorted(requested, key=lambda e: not is_non_causal(e)):  # bounds first
        if entry.name in results:
            continue
        summary, starts = _evaluate_jit(scenario, _unlabelled(entry), key, episodes, False, True,
                                        split_episodes)  # fmt: skip
        for name, found in {entry.name: summary, **starts}.items():
            results.setdefault(name, _result(name, found, found["episode_cost"], episodes))
    return {entry.name: results[entry.name] for entry in requested}


def evaluate_timed(
    scenario: Scenario,
    scheme: str | Scheme | BoundScheme,
    key: Array,
    episodes: int = 1000,
    name: str = "",
    split_episodes: bool = False,
) -> tuple[EvalResult, float, float]:
    """`evaluate`, compiled ahead of time: (result, compile seconds, run seconds), so that a
    scheme's time per cycle (run seconds / (episodes · horizon), all episodes vmapped) is
    measured without its compilation."""
    check_episodes(episodes, scenario)
    bound = bind(scheme, name)
    start = time.perf_counter()
    compiled = _evaluate_jit.lower(scenario, _unlabelled(bound), key, episodes=episodes,
                                   stacked=False, spread=split_episodes).compile()  # fmt: skip
    compiled_at = time.perf_counter()
    summary, episode_cost = jax.block_until_ready(compiled(scenario, _unlabelled(bound), key))
    done = time.perf_counter()
    result = _result(bound.name, summary, episode_cost, episodes)
    return result, compiled_at - start, done - compiled_at


def evaluate_stacked(
    scenarios: Scenario,
    scheme: str | Scheme | BoundScheme,
    key: Array,
    episodes: int,
    with_starts: bool = False,
    mesh: Mesh | None = None,
) -> dict[str, Array] | tuple[dict[str, Array], dict[str, dict[str, Array]]]:
    """Summaries (model §7) of one scheme on every scenario of a stack (leading axis),
    each on the same draws; the same compiled evaluation as `evaluate`, vmapped.

    With `with_starts`, returns (summaries, {start name: summaries}): for a non-causal bound,
    the summaries of the schemes it started from (`episode_metrics`), evaluated on the same
    keys in the same program, so a sweep need not evaluate them again. With `mesh` (the
    stack's leading axis a multiple of its size, e.g. placed by `devices.shard_leading`),
    each device evaluates its own block, and a block of one scenario runs unbatched: XLA:CPU
    (jax 0.10.2) runs a vmap over one scenario far slower, and crashed (SIGSEGV) on mpc's.
    """
    check_episodes(episodes, scenarios)
    size = scenarios.Phi.shape[0]
    if mesh is not None and size % mesh.size:
        raise ValueError(f"scenarios: a stack of {size} does not divide over the mesh's "
                         f"{mesh.size} devices; pad it first (devices.spread)")  # fmt: skip
    summary, starts = _evaluate_jit(scenarios, _unlabelled(bind(scheme)), key, episodes, True,
                                    mesh=mesh)  # fmt: skip
    return (summary, starts) if with_starts else summary


def _finite_mean(values: np.ndarray) -> float:
    """The mean of the finite values (NaN if there is none)."""
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def pooled(name: str, results: list[EvalResult]) -> EvalResult:
    """Pool the episodes of several evaluations (e.g. seeds of one agent) into one result."""
    costs = np.concatenate([r.episode_cost for r in results])
    conditional = np.concatenate([r.episode_conditional_cost for r in results])
    finite = np.isfinite(costs)
    episodes = [r.episodes for r in results]
    weights = np.array([r.episodes * (1 - r.nonfinite) for r in results])
    w = weights / max(weights.sum(), 1)

    def avg(attr: str) -> float:
        return float(np.dot(w, [getattr(r, attr) for r in results]))

    n = max(int(finite.sum()), 1)
    return EvalResult(
        scheme=name,
        cost_mean=_finite_mean(costs),
        cost_ci95=float(1.96 * costs[finite].std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan"),
        state_cost=avg("state_cost"),
        input_cost=avg("input_cost"),
        throughput=avg("throughput"),
        bandwidth_share=list(np.dot(w, [r.bandwidth_share for r in results])),
        diverged=float(np.average([r.diverged for r in results], weights=episodes)),
        nonfinite=float(1 - finite.mean()),
        expected_cost=avg("expected_cost"),
        conditional_cost=_finite_mean(conditional),
        episodes=len(costs),
        episode_cost=costs,
        episode_conditional_cost=conditional,
    )


# --------------------------------------------------------------------------- paired comparisons
# Every scheme evaluated with the same key sees the same initial states, channels and
# noises, so the per-episode cost difference to a reference scheme has far less variance
# than the difference of two independent means (model §7). A scheme *beats* the
# reference only when the whole 95% CI of the difference lies below 0, *trails* it when
# the CI lies above 0, and *ties* otherwise.

#: Two-sided 95% normal quantile.
Z95 = 1.96


@dataclasses.dataclass(frozen=True)
class PairedDifference:
    """Mean per-episode cost difference (scheme − reference) on the same draws."""

    scheme: str
    paired_vs: str
    diff_mean: float
    diff_ci95: float
    episodes: int  # episodes finite for both
    metric: str = "cost"  # one of PAIRED_METRICS

    @property
    def verdict(self) -> str:
        """ "beats", "trails" or "ties" the reference (the 95% CI against 0)."""
        return paired_verdict(self.diff_mean, self.diff_ci95)

    def to_dict(self) -> dict[str, Any]:
        return {"paired_vs": self.paired_vs, "diff_mean": self.diff_mean,
                "diff_ci95": self.diff_ci95, "paired_episodes": self.episodes,
                "paired_metric": self.metric}  # fmt: skip


#: What a paired difference compares, per episode: "cost", the sampled per-cycle cost that
#: every table reports, or "conditional_cost", its state noise averaged out given the
#: hub's information (`loop.reward.conditional_cost`): the same expectation, far less
#: variance; validation judges on it (`evaluation.selection`).
PAIRED_METRICS = ("cost", "conditional_cost")


def episode_values(result: EvalResult, metric: str) -> np.ndarray:
    """The result's per-episode values of `metric` (`PAIRED_METRICS`), as float64."""
    if metric not in PAIRED_METRICS:
        raise ValueError(f"metric: must be one of {PAIRED_METRICS}, got {metric!r}")
    return np.asarray(result.episode_cost if metric == "cost"
                      else result.episode_conditional_cost, np.float64)  # fmt: skip


def _per_episode(result: EvalResult, episodes: int, metric: str = "cost") -> np.ndarray:
    """The result's per-episode values of `metric` aligned with `episodes` reference
    episodes: a pooled result of k evaluations on the same key (k·E values) is averaged
    over its k parts per episode (the seed-averaged agent on exactly the reference's
    draws)."""
    costs = episode_values(result, metric)
    if costs.size == episodes:
        return costs
    if costs.size % episodes:
        raise ValueError(f"paired: {result.scheme!r} has {costs.size} episodes, "
                         f"not a multiple of the reference's {episodes}")  # fmt: skip
    return costs.reshape(-1, episodes).mean(axis=0)


def paired_difference(
    result: EvalResult, reference: EvalResult, metric: str = "cost"
) -> PairedDifference:
    """Paired difference of `result` to `reference`, both evaluated with the same key.

    Args:
      result: the scheme's evaluation (a `pooled` result of seeds is averaged per episode).
      reference: the reference scheme's evaluation on the same key and episode count.
      metric: "cost" (the sampled cost) or "conditional_cost" (`PAIRED_METRICS`).

    Returns:
      A `PairedDifference`: mean and 95% normal CI (1.96 s/√n) of the metric's per-episode
      difference result − reference over the episodes that are finite for both; NaN if
      fewer than two are.
    """
    ref = episode_values(reference, metric)
    mean, ci, n = paired_stats(_per_episode(result, ref.size, metric), ref)
    return PairedDifference(result.scheme, reference.scheme, mean, ci, n, metric)


def paired_verdict(diff_mean: float, diff_ci95: float) -> str:
    """ "beats" when the whole CI of the difference lies below 0, "trails" above, else "ties"."""
    if diff_mean + diff_ci95 < 0:
        return "beats"
    if diff_mean - diff_ci95 > 0:
        return "trails"
    return "ties"


def paired_stats(costs: Any, reference_costs: Any) -> tuple[float, float, int]:
    """(mean, 95% CI half-width, n) of the per-episode differences costs − reference_costs
    over the n episodes where both are finite (NaN, NaN, n when n < 2)."""
    diff = np.asarray(costs, np.float64) - np.asarray(reference_costs, np.float64)
    diff = diff[np.isfinite(diff)]
    n = diff.size
    if n < 2:
        return float("nan"), float("nan"), n
    return float(diff.mean()), float(Z95 * diff.std(ddof=1) / np.sqrt(n)), n


def format_table(
    results: list[EvalResult],
    title: str = "",
    reference: EvalResult | None = None,
    metric: str = "cost",
) -> str:
    """A fixed-width table: scheme, cost ± CI, state, input, throughput, diverged; with a
    `reference` (evaluated on the same key) also the paired difference of `metric`
    (`PAIRED_METRICS`) to it ± its CI and the verdict (beats / ties / trails)."""
    header = (
        f"{'scheme':<14}{'cost (95% CI)':>22}{'state':>11}{'input':>11}"
        f"{'bits/cycle':>12}{'diverged':>10}"
    )
    if reference is not None:
        paired = "paired 95% CI" if metric == "cost" else "conditional cost, paired 95% CI"
        label = f"vs {reference.scheme} ({paired})"
        width = max(34, len(label) + 2)
        header += f"{label:>{width}}"
    lines = [title] if title else []
    lines += [header, "-" * len(header)]
    for r in results:
        cost = f"{r.cost_mean:.4g} ± {r.cost_ci95:.2g}"
        line = (
            f"{r.scheme:<14}{cost:>22}{r.state_cost:>11.4g}{r.input_cost:>11.4g}"
            f"{r.throughput:>12.1f}{r.diverged:>9.1%}"
        )
        if reference is not None and r is not reference:
            d = paired_difference(r, reference, metric)
            line += f"{f'{d.diff_mean:+.3g} ± {d.diff_ci95:.2g} {d.verdict}':>{width}}"
        lines.append(line)
    return "\n".join(lines)
