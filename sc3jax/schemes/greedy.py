"""`greedy`: minimise the next-cycle expected cost tr(M P_t(B)) (model §1.12, §3.4)."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sc3jax.loop import channel, env
from sc3jax.loop.env import EnvState
from sc3jax.loop.scenario import Scenario
from sc3jax.schemes.planning import ZERO_SHARE, mirror_descent, nan_last
from sc3jax.schemes.rates import MAX_ENUMERATED_SENSORS, all_subsets, rate_fns, rising_branch
from sc3jax.schemes.registry import register

Array = jax.Array

#: Exponentiated-gradient iterations per start (steps: `planning.mirror_descent`).
GREEDY_ITERATIONS = 15
#: Fixed pseudo-random interior starts (Dirichlet(1), NumPy seed 0).
GREEDY_RANDOM_STARTS = 4


def greedy_starts(K: int) -> np.ndarray:
    """Moving starts (n, K): shares on the simplex.

    The equal split over every set of ≥ 2 sensors (K ≤ MAX_ENUMERATED_SENSORS; for larger K
    over all, all-but-one and all-but-two sensors) and GREEDY_RANDOM_STARTS fixed interior
    points. Exponentiated gradient keeps a zero share at zero, so the set starts are what
    explore "switch these sensors off"; single-sensor vertices are evaluated, not moved.
    """
    if K <= MAX_ENUMERATED_SENSORS:
        sets = all_subsets(K, min_size=2).astype(float)
    else:
        drop = [()] + [(i,) for i in range(K)] + list(itertools.combinations(range(K), 2))
        sets = np.ones((len(drop), K))
        for r, idx in enumerate(drop):
            sets[r, list(idx)] = 0.0
    shares = sets / sets.sum(axis=1, keepdims=True)
    rand = np.random.default_rng(0).dirichlet(np.ones(K), GREEDY_RANDOM_STARTS)
    return np.concatenate([shares, rand])


def expected_cost_fn(
    state: EnvState, scenario: Scenario
) -> tuple[Callable[[Array], Array], Callable[[Array], tuple[Array, Array]]]:
    """tr(M P_t(B)) and its gradient in B, for a batch of allocations B (n, K) (model §1.12).

    Same value as `jnp.trace(M @ env.posterior_cov(B, state, scenario))` (tested), written
    for speed with K×K quantities only: with D = diag(√π(B)), Y = C P C^T, H = C P M P C^T
    and Z = I + D Y D (⪰ I, factored by an unrolled Cholesky),

        tr(M P_t) = tr(M P) − tr(Z^{-1} D H D),
        ∂/∂π_k tr(M P_t) = −c_k^T P_t M P_t c_k = −(E H E^T)_kk,  E = I − Y D Z^{-1} D,

    (C P_t = E C P), times dπ_k/dB_k (forward mode, elementwise). The gradient is finite at
    π_k = 0, where autodiff through √π is not. Shares below ZERO_SHARE · B_max count as zero (a
    float32 rate at a near-zero bandwidth overflows γ; no rate exists there anyway).
    """
    s = scenario
    K = s.num_sensors
    sv = env.signal_variance(state.xhat, state.P, s)
    Y = s.C @ state.P @ s.C.T  # prior covariance of the sensor readings' signal
    H = s.C @ state.P @ s.M @ state.P @ s.C.T
    base = jnp.trace(s.M @ state.P)

    def precision(B: Array) -> Array:
        B = jnp.where(B > ZERO_SHARE * s.B_max, B, 0.0)
        D = channel.throughput_bits(channel.fbl_rate(B, state.h2, s.p, s.N0, s.T, s.eps), s.T)
        lam = channel.distortion_precision(D, s.rho, sv)
        return channel.total_noise_precision(lam, s.sigma_w2)

    def reduction(pi: Array, with_grad: bool) -> tuple[Array, Array | None]:
        d = [jnp.sqrt(pi[..., i]) for i in range(K)]
        eye = lambda i, j: 1.0 if i == j else 0.0  # noqa: E731
        L: list[list[Any]] = [[0.0] * K for _ in range(K)]  # Z = L L^T, unrolled
        for j in range(K):
            L[j][j] = jnp.sqrt(1.0 + d[j] ** 2 * Y[j, j] - sum(L[j][k] ** 2 for k in range(j)))
            for i in range(j + 1, K):
                Z_ij = d[i] * Y[i, j] * d[j]
                L[i][j] = (Z_ij - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
        U: list[list[Any]] = [[0.0] * K for _ in range(K)]  # L^{-1} D
        for c in range(K):
            for i in range(c, K):
                rhs = d[c] if i == c else 0.0
                U[i][c] = (rhs - sum(L[i][k] * U[k][c] for k in range(c, i))) / L[i][i]
        V: list[list[Any]] = [[0.0] * K for _ in range(K)]  # L^{-T} U = Z^{-1} D
        for c in range(K):
            for i in reversed(range(K)):
                V[i][c] = (U[i][c] - sum(L[k][i] * V[k][c] for k in range(i + 1, K))) / L[i][i]
        red = sum(d[i] * V[i][j] * H[j, i] for i in range(K) for j in range(K))
        if not with_grad:
            return red, None
        E = [[eye(k, j) - sum(Y[k, a] * d[a] * V[a][j] for a in range(K)) for j in range(K)]
             for k in range(K)]  # fmt: skip
        quad = [
            sum(E[k][a] * H[a, b] * E[k][b] for a in range(K) for b in range(K)) for k in range(K)
        ]
        return red, -jnp.stack(quad, axis=-1)

    def value(B: Array) -> Array:
        return base - reduction(precision(B), False)[0]

    def value_and_grad(B: Array) -> tuple[Array, Array]:
        pi, dpi = jax.jvp(precision, (B,), (jnp.ones_like(B),))
        red, g_pi = reduction(pi, True)
        return base - red, g_pi * dpi

    return value, value_and_grad


@register("greedy")
def greedy(key: Array, state: EnvState, scenario: Scenario) -> Array:
    """Minimise the next-cycle expected cost tr(M P_t(B)) over Σ B ≤ B_max (model §3.4).

    Spending more never hurts up to each sensor's rate peak pk_k (the argmax of R_k on
    [0, B_max], from `rates.rising_branch`) and never helps past it: tr(M P_t) is non-increasing
    in every π_k, hence in every R_k, and R_k(min(B_k, pk_k)) ≥ R_k(B_k). So B = min(B_max w,
    pk) with shares w on the simplex Δ^{K-1} covers Σ B ≤ B_max without loss (budget is left
    unspent exactly when a sensor is capped at its peak).
    Non-convex (rates are 0 below an onset), so: multistart exponentiated-gradient (mirror)
    descent on w, vectorised over the starts of `greedy_starts`. Each step is
    w ← w ⊙ exp(−η ĝ), renormalised, with ĝ the share gradient scaled to max |ĝ| = 1; a step
    that does not lower the cost is rejected and η halved, an accepted one grows η by 1.5
    (per start). The best of all starts, the K single-sensor vertices and the equal split
    is returned, so it is never worse than `equal` on this objective.
    Measured on 3000 paper-scenario states (20/50/100 kHz), float32 result scored in float64
    against a reference with 64 extra random starts and 800 steps: relative gap ≤ 1.1e-4
    (max), ≤ 3e-7 (mean), ≤ 3e-6 (99th percentile); 10 steps: ≤ 1e-3; 20 steps: ≤ 2e-5.
    Fixed step schedules needed 20–30 steps to reach ~1e-3, and with only the vertices and
    the equal split as starts they were up to 19% off. Deterministic (ignores `key`).
    """
    return greedy_search(state, scenario, GREEDY_ITERATIONS)


def greedy_search(state: EnvState, scenario: Scenario, iterations: int) -> Array:
    """greedy's search with `iterations` steps per start (the planners use fewer)."""
    K, dt = scenario.num_sensors, state.h2.dtype
    W0 = jnp.asarray(greedy_starts(K), dt)
    fixed = jnp.concatenate([jnp.full((1, K), 1.0 / K, dt), jnp.eye(K, dtype=dt)])
    return greedy_descent(state, scenario, W0, fixed, iterations)


def greedy_descent(
    state: EnvState, scenario: Scenario, W0: Array, fixed: Array, iterations: int
) -> Array:
    """greedy's search from the moving starts W0 (n, K) and the fixed shares `fixed` (m, K),
    which are evaluated, not moved (the first wins ties)."""
    s = scenario
    K, dt = s.num_sensors, state.h2.dtype
    value, value_and_grad = expected_cost_fn(state, s)
    _, pk = rising_branch(*rate_fns(state, s), s.B_max, K, dt)

    def bandwidth(W: Array) -> Array:
        return jnp.minimum(s.B_max * W, pk)

    def share_grad(W: Array) -> tuple[Array, Array]:
        f, g = value_and_grad(bandwidth(W))
        return f, jnp.where(s.B_max * W < pk, g * s.B_max, 0.0)

    W, f = mirror_descent(share_grad, W0, iterations)
    fixed = bandwidth(fixed)
    B = jnp.concatenate([fixed, bandwidth(W)])  # the first fixed wins ties (and all-NaN)
    f = jnp.concatenate([value(fixed), f])
    best = jnp.argmin(nan_last(f))
    return jnp.where(B[best] > ZERO_SHARE * s.B_max, B[best], 0.0)
