"""The `full` reference point (model §3.5): not a feasible allocation, a bound on information."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sc3jax.loop.env import EnvState
from sc3jax.loop.scenario import Scenario
from sc3jax.schemes.registry import register

Array = jax.Array


@register("full")
def full(key: Array, state: EnvState, scenario: Scenario) -> Array:
    """Reference point, not a feasible allocation: every sensor gets all of B_max."""
    return jnp.full((scenario.num_sensors,), 1.0, state.h2.dtype) * scenario.B_max
