"""The paper's simple baselines: equal and sensing-SNR allocation (model §3.1, §3.2)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sc3jax.loop.env import EnvState
from sc3jax.loop.scenario import Scenario
from sc3jax.schemes.registry import register

Array = jax.Array


@register("equal")
def equal(key: Array, state: EnvState, scenario: Scenario) -> Array:
    """B_k = B_max / K."""
    K = scenario.num_sensors
    return jnp.full((K,), 1.0 / K, state.h2.dtype) * scenario.B_max


@register("sensing")
def sensing(key: Array, state: EnvState, scenario: Scenario) -> Array:
    """B_k ∝ c_k^T P c_k / σ_w,k² with the prior P = P_{t|t-1} (sensing-SNR allocation)."""
    C = scenario.C
    snr = jnp.einsum("kn,nm,km->k", C, state.P, C) / jnp.maximum(scenario.sigma_w2, 1e-12)
    total = jnp.sum(snr)
    K = scenario.num_sensors
    share = jnp.where(total > 0, snr / jnp.where(total > 0, total, 1.0), 1.0 / K)
    return share * scenario.B_max
