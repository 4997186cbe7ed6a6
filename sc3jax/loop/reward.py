"""The training reward: one definition for every trainer and adapter (model §1.12).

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

from sc3jax.loop.scenario import Scenario

Array = jax.Array
REWARDS = ("sampled", "expected")


def cost_floor(scenario: Scenario) -> Array:
    """tr(S V): the per-cycle cost with perfect state knowledge, which no allocation reaches
    (model §1.12)."""
    return jnp.trace(scenario.S @ scenario.V)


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
