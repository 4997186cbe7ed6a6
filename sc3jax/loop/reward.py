"""The training reward: one definition for every trainer and adapter (model §1.12); and
the episode's cost with its noise averaged out, which validation judges (model §7).

"sampled" is the environment's reward r_t = −c_t; "expected" is −(tr(S V) + tr(M P_t)),
the per-cycle cost that the LQG separation identity attributes to this cycle's
allocation (the same long-run objective, with far lower variance). Both are
multiplied by a reward scale.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from sc3jax.loop.env import EnvState
from sc3jax.loop.scenario import Scenario

Array = jax.Array
REWARDS = ("sampled", "expected")


def cost_floor(scenario: Scenario) -> Array:
    """tr(S V): the per-cycle cost with perfect state knowledge, which no allocation reaches
    (model §1.12)."""
    return jnp.trace(scenario.S @ scenario.V)


def expected_value_to_go(state: EnvState, scenario: Scenario) -> Array:
    """E[xᵀ S x | the hub's information] = x̂ᵀ S x̂ + tr(S P) of a state's prior (model §1.12)."""
    return state.xhat @ scenario.S @ state.xhat + jnp.trace(scenario.S @ state.P)


def conditional_cost(final_state: EnvState, expected_costs: Array, scenario: Scenario) -> Array:
    """An episode's per-cycle cost with the state noise averaged out (model §1.12, §7).

    Summing the separation identity over the N cycles of an episode started by `env.reset`
    (prior x̂ = 0, P = P1) gives

        E[Σ_t c_t] = tr(S P1) + N tr(S V) + E[Σ_t tr(M P_t)] − E[x_{N+1}ᵀ S x_{N+1}],

    so Y = tr(S V) + mean_t tr(M P_t) + (tr(S P1) − x̂_{N+1}ᵀ S x̂_{N+1} − tr(S P_{N+1})) / N
    has the expectation of the per-cycle cost mean_t c_t for every allocation that uses
    only the hub's information (the end term replaced by its conditional expectation). Y
    depends on the episode's channels and on x̂ only, not on the process and measurement
    noise, so paired differences of Y vary far less than those of the sampled cost
    wherever that noise dominates (model §7 gives measured ratios).

    Args:
      final_state: the state after the episode's last cycle (`run_episode`'s first output).
      expected_costs: (N,) tr(M P_t) of every cycle (`info["expected_cost"]`).
      scenario: the loop.

    Returns:
      Y, a scalar in the episode's dtype.
    """
    start = jnp.trace(scenario.S @ scenario.P1)
    end = expected_value_to_go(final_state, scenario)
    horizon = expected_costs.shape[0]
    return cost_floor(scenario) + jnp.mean(expected_costs) + (start - end) / horizon


def make_training_reward(
    kind: str, scale: float, scenario: Scenario
) -> Callable[[Array, dict[str, Any]], tuple[Array, Array]]:
    """The training reward of a step, for reward `kind` in `REWARDS` (model §1.12).

    Args:
      kind: "sampled" (−c_t) or "expected" (−(tr(SV) + tr(M P_t))).
      scale: the reward scale (a positive float).
      scenario: the loop (tr(SV) is computed once, here).

    Returns:
      reward_fn(reward, info) -> (scale · signal, expected cycle cost tr(SV) + tr(M P_t)),
      with `reward` and `info` as returned by a step.
    """
    if kind not in REWARDS:
        raise ValueError(f"reward: must be one of {REWARDS}, got {kind!r}")
    floor = cost_floor(scenario)

    def reward_fn(reward: Array, info: dict[str, Any]) -> tuple[Array, Array]:
        expected = floor + info["expected_cost"]
        signal = -expected if kind == "expected" else reward
        return scale * signal, expected

    return reward_fn
