"""One episode of a scheme, and the episode's channels read from its key (model §1.10, §1.13).

The evaluator and the non-causal `prescient` planner share this one episode mechanism,
so a sequence recorded here is exactly the one the evaluator replays.

Key layout of an episode key: ``k_reset, k_steps = split(key)``; the cycle keys are
``split(k_steps, horizon)``; `env.reset` draws the first channel from ``split(k_reset)[1]``
and cycle t's step draws the next channel from ``split(cycle_key_t, 3)[2]``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sc3jax.loop import channel, env
from sc3jax.loop.scenario import Scenario
from sc3jax.schemes.registry import Scheme

Array = jax.Array

#: Salt folded into each cycle's key to make the key a scheme may use: a fixed constant,
#: so a stochastic scheme's draws are independent of the environment's noise and the
#: same for every scheme evaluated on the same key (model §1.13).
SCHEME_KEY_SALT = 0x5C3


def scheme_key(cycle_key: Array) -> Array:
    """The key a scheme may use in a cycle, independent of the environment's noise."""
    return jax.random.fold_in(cycle_key, SCHEME_KEY_SALT)


def cycle_keys(key: Array, scenario: Scenario) -> tuple[Array, Array]:
    """(reset key, cycle keys (horizon,)) of an episode key."""
    k_reset, k_steps = jax.random.split(key)
    return k_reset, jax.random.split(k_steps, scenario.horizon)


def run_episode(
    key: Array, scenario: Scenario, scheme: Scheme
) -> tuple[env.EnvState, dict[str, Array]]:
    """Run `scheme` for the full horizon (no reset on divergence, model §1.10).

    Returns:
      (final state, per-cycle arrays with a leading horizon axis): the `env.step_bandwidth`
      info (cost, state_cost, input_cost, throughput (K,), bandwidth (K,), expected_cost, ...)
      and `h2` (K,), the channel the scheme saw.
    """
    k_reset, keys = cycle_keys(key, scenario)
    state, _ = env.reset(k_reset, scenario)

    def cycle(state: env.EnvState, k: Array) -> tuple[env.EnvState, dict[str, Array]]:
        B = scheme(scheme_key(k), state, scenario)
        h2 = state.h2
        state, _, _, _, info = env.step_bandwidth(k, state, B, scenario)
        return state, {**info, "h2": h2}

    return jax.lax.scan(cycle, state, keys)


def channel_sequence(key: Array, scenario: Scenario) -> Array:
    """|h_{k,t}|² (horizon, K) of the episode of `key`, without running it: the channel draws
    do not depend on the allocation (model §1.13), so a non-causal planner may read them."""
    k_reset, keys = cycle_keys(key, scenario)
    first = channel.draw_channel(jax.random.split(k_reset)[1], scenario.g)
    later = jax.vmap(lambda k: channel.draw_channel(jax.random.split(k, 3)[2], scenario.g))(
        keys[:-1]
    )
    return jnp.concatenate([first[None], later])
