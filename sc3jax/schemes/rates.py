"""Shared pieces of the rate-aware schemes: each sensor's rate curve R_k(B), its onset and
peak on [0, B_max], and subset enumeration (model §1.3, §3.3).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sc3jax.loop import channel
from sc3jax.loop.env import EnvState
from sc3jax.loop.scenario import Scenario

Array = jax.Array

#: Geometric scan of each rate curve on [1e-4, 1]·B_max (brackets its onset and peak).
COMM_SCAN_POINTS = 48
#: Bisection steps for the onset and the peak (each bracket is one scan cell, ~21% wide).
COMM_BISECTIONS = 24
#: Up to this many sensors every subset is enumerated; above it, only structured subsets.
MAX_ENUMERATED_SENSORS = 6
#: Onset and peak given to a sensor whose rate is 0 on the whole scan, in units of B_max:
#: any value > 1 makes every active set containing it exceed the budget (infeasible).
DEAD_SENSOR_FACTOR = 2.0


def all_subsets(K: int, min_size: int = 1) -> np.ndarray:
    """Indicator rows (S, K) of every subset of {0..K-1} with at least `min_size` members."""
    rows = [[(i >> k) & 1 for k in range(K)] for i in range(1, 2**K)]
    return np.array([r for r in rows if sum(r) >= min_size], dtype=bool).reshape(-1, K)


def rate_fns(
    state: EnvState, scenario: Scenario
) -> tuple[Callable[[Array], Array], Callable[[Array], tuple[Array, Array]]]:
    """B (..., K) -> R_k(B_k) (model §1.3) on the channel of `state`, and B -> (R, R')
    elementwise (forward mode)."""
    return channel_rate_fns(state.h2, scenario)


def channel_rate_fns(
    h2: Array, scenario: Scenario
) -> tuple[Callable[[Array], Array], Callable[[Array], tuple[Array, Array]]]:
    """`rate_fns` on the channel energies h2 (K,)."""
    s = scenario

    def rate(B: Array) -> Array:
        return channel.fbl_rate(B, h2, s.p, s.N0, s.T, s.eps)

    def slope(B: Array) -> tuple[Array, Array]:
        return jax.jvp(rate, (B,), (jnp.ones_like(B),))

    return rate, slope


def rising_branch(
    rate: Callable[[Array], Array],
    slope: Callable[[Array], tuple[Array, Array]],
    B_max: Array,
    K: int,
    dtype: Any,
) -> tuple[Array, Array]:
    """Onset b0_k (first B with R_k > 0) and peak pk_k (argmax of R_k on [0, B_max]), each (K,).

    A geometric scan brackets both to one cell; bisection on the sign of R (onset) and of
    R' (peak) refines them. Sensors with R_k ≡ 0 on the scan get b0 = pk =
    DEAD_SENSOR_FACTOR · B_max, so that every active set containing them is infeasible.
    """
    n = COMM_SCAN_POINTS
    grid = B_max * jnp.geomspace(1e-4, 1.0, n, dtype=dtype)
    Rg = rate(jnp.broadcast_to(grid[:, None], (n, K)))
    j = jnp.argmax(Rg, axis=0)
    i0 = jnp.argmax(Rg > 0, axis=0)
    alive = jnp.max(Rg, axis=0) > 0
    below = lambda i: jnp.where(i > 0, grid[jnp.maximum(i - 1, 0)], 0.0)  # noqa: E731

    def peak_step(_: int, c: tuple[Array, Array]) -> tuple[Array, Array]:
        a, b = c
        m = 0.5 * (a + b)
        R, dR = slope(m)
        right = (dR > 0) | ((R <= 0) & (m < grid[j]))  # left of the peak (or of the onset)
        return jnp.where(right, m, a), jnp.where(right, b, m)

    a, _ = jax.lax.fori_loop(
        0, COMM_BISECTIONS, peak_step, (below(j), grid[jnp.minimum(j + 1, n - 1)])
    )
    pk = jnp.where((j == n - 1) & (slope(jnp.full((K,), B_max, dtype))[1] > 0), B_max, a)

    def onset_step(_: int, c: tuple[Array, Array]) -> tuple[Array, Array]:
        a, b = c
        m = 0.5 * (a + b)
        pos = rate(m) > 0
        return jnp.where(pos, a, m), jnp.where(pos, m, b)

    _, b0 = jax.lax.fori_loop(0, COMM_BISECTIONS, onset_step, (below(i0), grid[i0]))
    b0 = jnp.minimum(b0, pk)
    dead = DEAD_SENSOR_FACTOR * B_max
    return jnp.where(alive, b0, dead), jnp.where(alive, pk, dead)


def peak_bandwidth(h2: Array, scenario: Scenario) -> Array:
    """pk (K,): each sensor's rate peak on [0, B_max] on the channel h2 (`rising_branch`)."""
    K = scenario.num_sensors
    return rising_branch(*channel_rate_fns(h2, scenario), scenario.B_max, K, h2.dtype)[1]
