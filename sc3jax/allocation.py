"""Bandwidth-allocation schemes (SPEC §3) behind one signature, and their registry.

Every scheme is a pure, jittable function

    scheme(key, state: EnvState, scenario: Scenario) -> B  (K,) in Hz

that uses only what the hub knows before it allocates: the channel
`state.h2` and the twin's prior (`state.xhat`, `state.P`). All but `full`
return B_k ≥ 0 with Σ_k B_k ≤ B_max.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from sc3jax.env import EnvState
from sc3jax.scenario import Scenario

Array = jax.Array
Scheme = Callable[[Array, EnvState, Scenario], Array]


def equal(key: Array, state: EnvState, scenario: Scenario) -> Array:
    """B_k = B_max / K."""
    K = scenario.num_sensors
    return jnp.full((K,), 1.0 / K, state.h2.dtype) * scenario.B_max


def sensing(key: Array, state: EnvState, scenario: Scenario) -> Array:
    """B_k ∝ c_k^T P c_k / σ_w,k² with the prior P = P_{t|t-1} (sensing-SNR allocation)."""
    C = scenario.C
    snr = jnp.einsum("kn,nm,km->k", C, state.P, C) / jnp.maximum(scenario.sigma_w2, 1e-12)
    total = jnp.sum(snr)
    K = scenario.num_sensors
    share = jnp.where(total > 0, snr / jnp.where(total > 0, total, 1.0), 1.0 / K)
    return share * scenario.B_max


def full(key: Array, state: EnvState, scenario: Scenario) -> Array:
    """Reference point, not a feasible allocation: every sensor gets all of B_max."""
    return jnp.full((scenario.num_sensors,), 1.0, state.h2.dtype) * scenario.B_max


SCHEMES: dict[str, Scheme] = {
    "equal": equal,
    "sensing": sensing,
    "full": full,
}


def get_scheme(name: str) -> Scheme:
    """The scheme registered under `name`; unknown names raise a `ValueError` listing them."""
    try:
        return SCHEMES[name]
    except KeyError:
        raise ValueError(
            f"scheme: unknown scheme {name!r}; known schemes are {sorted(SCHEMES)}"
        ) from None
