"""A trained actor as a scheme (model §3.6 `drl`, §3.7 `scheduling`)."""

from __future__ import annotations

from collections.abc import Callable

import jax

from sc3jax.loop.env import EnvState, observe
from sc3jax.loop.scenario import Scenario
from sc3jax.loop.wrappers import get_action_map
from sc3jax.schemes.registry import Scheme

Array = jax.Array


def actor_scheme(
    actor: Callable[..., Array],
    action: str = "allocation",
    reads_scenario: bool = False,
    reads_key: bool = False,
) -> Scheme:
    """The scheme B = action_map(actor(o_t), B_max) of an actor on the hub's observation.

    Args:
      actor: obs -> action (deterministic), e.g. `sc3jax.agents.make_actor(state, config)`;
        with `reads_scenario`, (obs, scenario) -> action (an actor for any scenario).
      action: the actor's action type, a key of `sc3jax.loop.wrappers.ACTION_MAPS`
        ("allocation": eq. B_k; "scheduling": equal split over the scheduled sensors).
      reads_scenario: whether `actor` takes the scenario as its second argument.
      reads_key: whether `actor` takes the cycle's scheme key as its third (with
        `reads_scenario`): a residual actor whose prior samples (model §6.4).

    Returns:
      scheme(key, state, scenario) -> B (K,); the key goes to the actor where it reads it.
    """
    action_map = get_action_map(action)

    def scheme(key: Array, state: EnvState, scenario: Scenario) -> Array:
        obs = observe(state, scenario)
        if reads_key:
            action = actor(obs, scenario, key)
        else:
            action = actor(obs, scenario) if reads_scenario else actor(obs)
        return action_map(action, scenario.B_max)

    return scheme
