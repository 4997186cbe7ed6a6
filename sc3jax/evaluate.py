"""Evaluation of allocation schemes with common random numbers (SPEC §1, §5).

Every episode runs the full horizon (no early termination); an episode counts
as *diverged* if the early-termination rule (c_t > cost_threshold for
`unstable_steps` consecutive cycles) was met at some point. Episode keys are
derived from the evaluation key alone, so every scheme evaluated with the same
key sees the same initial states, channel draws and noises. Per-cycle costs
that are not finite (float32 overflow in a runaway loop) are counted in
`nonfinite` and never averaged in.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sc3jax import env, ppo
from sc3jax.allocation import Scheme, get_scheme
from sc3jax.scenario import Scenario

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


def _scheme_key(step_key: Array) -> Array:
    """The key a scheme may use in a cycle, independent of the environment's noise."""
    return jax.random.fold_in(step_key, 0x5C3)


def rollout(key: Array, scenario: Scenario, scheme: Scheme) -> dict[str, Array]:
    """One full-horizon episode; per-episode means of the SPEC §1 metrics.

    Returns per-cycle means over the episode of cost, state_cost, input_cost,
    throughput (total bits per cycle, Σ_k D_k), bandwidth_share (K,) = B_k/B_max,
    expected_cost (tr(M P_t)), plus `diverged` and `finite` flags.
    """
    k_reset, k_steps = jax.random.split(key)
    state, _ = env.reset(k_reset, scenario)

    def cycle(state: env.EnvState, k: Array) -> tuple[env.EnvState, dict[str, Array]]:
        B = scheme(_scheme_key(k), state, scenario)
        state, _, _, _, info = env.step_bandwidth(k, state, B, scenario)
        out = {name: info[name] for name in ("cost", "state_cost", "input_cost", "expected_cost")}
        out["throughput"] = jnp.sum(info["throughput"])
        out["bandwidth_share"] = B / scenario.B_max
        return state, out

    state, per_cycle = jax.lax.scan(cycle, state, jax.random.split(k_steps, scenario.horizon))
    means = jax.tree.map(lambda a: jnp.mean(a, axis=0), per_cycle)
    finite = jnp.all(jnp.isfinite(per_cycle["cost"]))
    return {**means, "diverged": state.diverged | ~finite, "finite": finite}


def episode_metrics(scenario: Scenario, scheme: Scheme, key: Array, episodes: int) -> dict:
    """Per-episode metrics of `episodes` episodes, vmapped (pure; jit/vmap over scenarios)."""
    keys = jax.random.split(key, episodes)
    return jax.vmap(rollout, in_axes=(0, None, None))(keys, scenario, scheme)


def summarize(metrics: dict[str, Array]) -> dict[str, Array]:
    """Mean over finite episodes with a 95% normal CI on the per-cycle cost (pure)."""
    finite = metrics["finite"]
    n = jnp.maximum(jnp.sum(finite), 1)

    def mean(a: Array) -> Array:
        mask = finite.reshape(finite.shape + (1,) * (a.ndim - 1))
        return jnp.sum(jnp.where(mask, a, 0.0), axis=0) / n

    cost = metrics["cost"]
    var = jnp.sum(jnp.where(finite, (cost - mean(cost)) ** 2, 0.0)) / jnp.maximum(n - 1, 1)
    names = ("cost", "state_cost", "input_cost", "throughput", "bandwidth_share", "expected_cost")
    out = {name: mean(metrics[name]) for name in names}
    out["cost_ci95"] = 1.96 * jnp.sqrt(var / n)
    out["diverged"] = jnp.mean(metrics["diverged"].astype(cost.dtype))
    out["nonfinite"] = jnp.mean((~finite).astype(cost.dtype))
    return out


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """One scheme's evaluation (host floats); `episode_cost` keeps the per-episode means."""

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
    episodes: int
    episode_cost: np.ndarray = dataclasses.field(repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in RESULT_KEYS}
        d.update(nonfinite=self.nonfinite, expected_cost=self.expected_cost, episodes=self.episodes)
        return d


@functools.partial(jax.jit, static_argnames=("scheme", "episodes"))
def _evaluate_jit(scenario: Scenario, scheme: Scheme, key: Array, episodes: int):
    metrics = episode_metrics(scenario, scheme, key, episodes)
    return summarize(metrics), metrics["cost"]


def _check_episodes(episodes: int) -> None:
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 2:
        raise ValueError(f"episodes: must be an integer >= 2, got {episodes!r}")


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
        episodes=episodes,
        episode_cost=np.asarray(episode_cost),
    )


def evaluate(
    scenario: Scenario, scheme: str | Scheme, key: Array, episodes: int = 1000, name: str = ""
) -> EvalResult:
    """Evaluate one scheme (a registered name or a `Scheme` function) over `episodes`
    full-horizon episodes; same `key` → same random draws for every scheme."""
    _check_episodes(episodes)
    fn = get_scheme(scheme) if isinstance(scheme, str) else scheme
    summary, episode_cost = _evaluate_jit(scenario, fn, key, episodes)
    label = name or (scheme if isinstance(scheme, str) else getattr(fn, "__name__", "scheme"))
    return _result(label, summary, episode_cost, episodes)


@functools.partial(jax.jit, static_argnames=("config", "episodes"))
def _evaluate_agent_jit(scenario, state, config, key, episodes):
    scheme = ppo.agent_scheme(state, config)
    metrics = episode_metrics(scenario, scheme, key, episodes)
    return summarize(metrics), metrics["cost"]


def evaluate_agent(
    scenario: Scenario,
    state: ppo.TrainState,
    config: ppo.PPOConfig,
    key: Array,
    episodes: int = 1000,
    name: str = "drl",
) -> EvalResult:
    """Evaluate a trained PPO agent as scheme `drl` (deterministic mean action, SPEC §3);
    the parameters are an argument, so agents of one config share one compilation."""
    _check_episodes(episodes)
    summary, episode_cost = _evaluate_agent_jit(scenario, state, config, key, episodes)
    return _result(name, summary, episode_cost, episodes)


def pooled(name: str, results: list[EvalResult]) -> EvalResult:
    """Pool the episodes of several evaluations (e.g. seeds of one agent) into one result."""
    costs = np.concatenate([r.episode_cost for r in results])
    finite = np.isfinite(costs)
    episodes = [r.episodes for r in results]
    weights = np.array([r.episodes * (1 - r.nonfinite) for r in results])
    w = weights / max(weights.sum(), 1)

    def avg(attr: str) -> float:
        return float(np.dot(w, [getattr(r, attr) for r in results]))

    n = max(int(finite.sum()), 1)
    return EvalResult(
        scheme=name,
        cost_mean=float(costs[finite].mean()) if finite.any() else float("nan"),
        cost_ci95=float(1.96 * costs[finite].std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan"),
        state_cost=avg("state_cost"),
        input_cost=avg("input_cost"),
        throughput=avg("throughput"),
        bandwidth_share=list(np.dot(w, [r.bandwidth_share for r in results])),
        diverged=float(np.average([r.diverged for r in results], weights=episodes)),
        nonfinite=float(1 - finite.mean()),
        expected_cost=avg("expected_cost"),
        episodes=len(costs),
        episode_cost=costs,
    )


def format_table(results: list[EvalResult], title: str = "") -> str:
    """A fixed-width table: scheme, cost ± CI, state, input, throughput, diverged."""
    header = (
        f"{'scheme':<14}{'cost (95% CI)':>22}{'state':>11}{'input':>11}"
        f"{'bits/cycle':>12}{'diverged':>10}"
    )
    lines = [title] if title else []
    lines += [header, "-" * len(header)]
    for r in results:
        cost = f"{r.cost_mean:.4g} ± {r.cost_ci95:.2g}"
        lines.append(
            f"{r.scheme:<14}{cost:>22}{r.state_cost:>11.4g}{r.input_cost:>11.4g}"
            f"{r.throughput:>12.1f}{r.diverged:>9.1%}"
        )
    return "\n".join(lines)
