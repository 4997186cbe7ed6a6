"""A trained actor as a scheme (model §3.6 `drl`, §3.7 `scheduling`)."""

from __future__ import annotations

from collections.abc import Callable

import jax

from sc3jax.loop.env import EnvState, Observation, observe
from sc3jax.loop.scenario import Scenario
from sc3jax.loop.wrappers import get_action_map
from sc3jax.schemes.registry import Scheme

Array = jax.Array


def actor_scheme(actor: Callable[[Observation], Array], action: str = "allocation") -> Scheme:
    """The scheme B = action_map(actor(o_t), B_max) of an actor on the hub's observation.

    Args:
      actor: obs -> action (deterministic), e.g. `sc3jax.agents.make_actor(state, config)`.
      action: the actor's action type, a key of `sc3jax.loop.wrappers.ACTION_MAPS`
        ("allocation": eq. B_k; "scheduling": equal split over the scheduled sensors).

    Returns:
      scheme(key, state, scenario) -> B (K,); the key is unused.
    """
    action_map = get_action_map(action)

    def scheme(key: Array, state: EnvState, scenario: Scenario) -> Array:
        return action_map(actor(observe(state, scenario)), scenario.B_max)

    return scheme
