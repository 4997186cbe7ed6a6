"""`greedy`: minimise the next-cycle expected cost tr(M P_t(B)) (model §1.12, §3.4)."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sc3jax.loop import channel, env
from sc3jax.loop.control import MAX_UNROLLED_SENSORS, psd_factor, solve
from sc3jax.loop.env import EnvState
from sc3jax.loop.scenario import Scenario
from sc3jax.schemes import planning
from sc3jax.schemes.planning import ZERO_SHARE, mirror_descent, nan_last
from sc3jax.schemes.rates import MAX_ENUMERATED_SENSORS, all_subsets, rate_fns, rising_branch
from sc3jax.schemes.registry import register

Array = jax.Array

#: Exponentiated-gradient iterations per start (steps: `planning.mirror_descent`).
GREEDY_ITERATIONS = 15
#: Fixed pseudo-random interior starts (Dirichlet(1), NumPy seed 0).
GREEDY_RANDOM_STARTS = 4


#: Up to this many sensors the moving starts drop every single sensor and every pair from
#: the full set (K(K+1)/2 + 1 sets); above, ranked prefixes replace the pairs.
MAX_PAIR_DROP_SENSORS = 16


def greedy_starts(K: int) -> np.ndarray:
    """The fixed moving starts (n, K): shares on the simplex.

    The equal split over every set of ≥ 2 sensors (K ≤ MAX_ENUMERATED_SENSORS); over all,
    all-but-one and all-but-two sensors (K ≤ MAX_PAIR_DROP_SENSORS); over all and
    all-but-one sensors (larger K, where `ranked_prefix_starts` adds K − 1 more); then
    GREEDY_RANDOM_STARTS fixed interior points (Dirichlet(1), NumPy seed 0).
    Exponentiated gradient keeps a zero share at zero, so the set starts are what explore
    "switch these sensors off"; single-sensor vertices are evaluated, not moved.
    """
    if K <= MAX_ENUMERATED_SENSORS:
        sets = all_subsets(K, min_size=2).astype(float)
    else:
        pairs = K <= MAX_PAIR_DROP_SENSORS
        drop = [()] + [(i,) for i in range(K)]
        drop += list(itertools.combinations(range(K), 2)) if pairs else []
        sets = np.ones((len(drop), K))
        for row, idx in enumerate(drop):
            sets[row, list(idx)] = 0.0
    shares = sets / sets.sum(axis=1, keepdims=True)
    rand = np.random.default_rng(0).dirichlet(np.ones(K), GREEDY_RANDOM_STARTS)
    return np.concatenate([shares, rand])


def ranked_prefix_starts(vertex_cost: Array) -> Array:
    """Moving starts added above MAX_PAIR_DROP_SENSORS sensors, (K − 1, K): the equal split
    over the m best sensors, m = 2..K, ranked by the cost each reaches alone with the whole
    budget (`vertex_cost`, (K,)), as `communication` ranks its active sets by SNR. Linear in
    K where the K(K−1)/2 pairs are not. Measured at K = 10 and 16 (100 states each, 20–200
    kHz) against a 120-step reference from all these starts and 64 more: mean relative gap
    3e−4 to 9e−4 from the prefixes alone, 5e−4 to 7e−4 with all-but-one added, 3e−5 to
    3e−4 from the pair drops instead (so those are kept up to MAX_PAIR_DROP_SENSORS)."""
    K, dt = vertex_cost.shape[-1], vertex_cost.dtype
    rank = jnp.argsort(jnp.argsort(nan_last(vertex_cost)))  # 0 for the best sensor alone
    sizes = jnp.arange(2, K + 1, dtype=dt)[:, None]
    return (rank[None, :] < sizes).astype(dt) / sizes


def expected_cost_fn(
    state: EnvState, scenario: Scenario
) -> tuple[Callable[[Array], Array], Callable[[Array], tuple[Array, Array]]]:
    """tr(M P_t(B)) and its gradient in B, for a batch of allocations B (n, K) (model §1.12).

    Same value as `jnp.trace(M @ env.posterior_cov(B, state, scenario))` (tested). The
    gradient is finite at π_k = 0, where autodiff through √π is not: it is the closed form
    ∂/∂π_k tr(M P_t) = −c_k^T P_t M P_t c_k, times dπ_k/dB_k (forward mode, elementwise).
    Shares below ZERO_SHARE · B_max count as zero (a float32 rate at a near-zero bandwidth
    overflows γ; no rate exists there anyway). Up to MAX_UNROLLED_SENSORS sensors it is
    written with K×K quantities, unrolled (`_sensor_form`); above, with n×n ones
    (`_state_form`), whose cost per allocation grows as K n² + n³.
    """
    s = scenario
    sv = env.signal_variance(state.xhat, state.P, s)

    def precision(B: Array) -> Array:
        B = jnp.where(B > ZERO_SHARE * s.B_max, B, 0.0)
        D = channel.throughput_bits(channel.fbl_rate(B, state.h2, s.p, s.N0, s.T, s.eps), s.T)
        lam = channel.distortion_precision(D, s.rho, sv)
        return channel.total_noise_precision(lam, s.sigma_w2)

    cost = _sensor_form if s.num_sensors <= MAX_UNROLLED_SENSORS else _state_form
    cost_and_grad = cost(state.P, s)

    def value(B: Array) -> Array:
        return cost_and_grad(precision(B), False)[0]

    def value_and_grad(B: Array) -> tuple[Array, Array]:
        pi, dpi = jax.jvp(precision, (B,), (jnp.ones_like(B),))
        f, g_pi = cost_and_grad(pi, True)
        return f, g_pi * dpi

    return value, value_and_grad


CostAndGrad = Callable[[Array, bool], tuple[Array, Array | None]]


def _sensor_form(P: Array, scenario: Scenario) -> CostAndGrad:
    """π (n, K) -> (tr(M P_t), its gradient in π or None) with K×K quantities, unrolled:
    with D = diag(√π), Y = C P C^T, H = C P M P C^T and Z = I + D Y D (⪰ I, factored by an
    unrolled Cholesky),

        tr(M P_t) = tr(M P) − tr(Z^{-1} D H D),
        ∂/∂π_k tr(M P_t) = −(E H E^T)_kk,  E = I − Y D Z^{-1} D  (C P_t = E C P).
    """
    s = scenario
    K = s.num_sensors
    Y = s.C @ P @ s.C.T  # prior covariance of the sensor readings' signal
    H = s.C @ P @ s.M @ P @ s.C.T
    base = jnp.trace(s.M @ P)

    def cost_and_grad(pi: Array, with_grad: bool) -> tuple[Array, Array | None]:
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
            return base - red, None
        E = [[eye(k, j) - sum(Y[k, a] * d[a] * V[a][j] for a in range(K)) for j in range(K)]
             for k in range(K)]  # fmt: skip
        quad = [
            sum(E[k][a] * H[a, b] * E[k][b] for a in range(K) for b in range(K)) for k in range(K)
        ]
        return base - red, -jnp.stack(quad, axis=-1)

    return cost_and_grad


def _state_form(P: Array, scenario: Scenario) -> CostAndGrad:
    """π (n, K) -> (tr(M P_t), its gradient in π or None) with n×n quantities: with a square
    root P = L L^T (`control.psd_factor`, so a singular P is fine), F = C L (rows
    f_k = L^T c_k), N = L^T M L and S = I + F^T Π F (⪰ I),

        P_t = L S^{-1} L^T,  tr(M P_t) = tr(S^{-1} N),
        ∂/∂π_k tr(M P_t) = −f_k^T S^{-1} N S^{-1} f_k

    (Woodbury; exact at π_k = 0). S is solved by `control.solve` (pivot-free: S ⪰ I).
    """
    s = scenario
    L = psd_factor(P)
    F = s.C @ L
    N = L.T @ s.M @ L
    eye = jnp.eye(s.num_states, dtype=P.dtype)

    def one(pi: Array, with_grad: bool) -> tuple[Array, Array | None]:
        S = eye + planning.matmul(F.T, pi[:, None] * F)
        S_inv = solve(S, eye)
        X = planning.matmul(S_inv, N)
        f = jnp.trace(X)
        if not with_grad:
            return f, None
        G = planning.matmul(X, S_inv)  # S^{-1} N S^{-1}
        return f, -jnp.sum(planning.matmul(F, G) * F, axis=-1)

    def cost_and_grad(pi: Array, with_grad: bool) -> tuple[Array, Array | None]:
        return jax.vmap(lambda p: one(p, with_grad))(pi)

    return cost_and_grad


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
    """greedy's search with `iterations` steps per start (the planners use fewer).

    The moving starts are `greedy_starts` (and `ranked_prefix_starts` above
    MAX_PAIR_DROP_SENSORS sensors); the equal split and the K single-sensor vertices are evaluated,
    not moved (the equal split wins ties, and an all-NaN search).
    """
    s = scenario
    K, dt = s.num_sensors, state.h2.dtype
    value, value_and_grad = expected_cost_fn(state, s)
    _, pk = rising_branch(*rate_fns(state, s), s.B_max, K, dt)

    def bandwidth(W: Array) -> Array:
        return jnp.minimum(s.B_max * W, pk)

    def share_grad(W: Array) -> tuple[Array, Array]:
        f, g = value_and_grad(bandwidth(W))
        return f, jnp.where(s.B_max * W < pk, g * s.B_max, 0.0)

    B_fixed = bandwidth(jnp.concatenate([jnp.full((1, K), 1.0 / K, dt), jnp.eye(K, dtype=dt)]))
    f_fixed = value(B_fixed)
    W0 = jnp.asarray(greedy_starts(K), dt)
    if K > MAX_PAIR_DROP_SENSORS:
        W0 = jnp.concatenate([W0, ranked_prefix_starts(f_fixed[1:])])
    W, f = mirror_descent(share_grad, W0, iterations)
    B = jnp.concatenate([B_fixed, bandwidth(W)])
    f = jnp.concatenate([f_fixed, f])
    best = jnp.argmin(nan_last(f))
    return jnp.where(B[best] > ZERO_SHARE * s.B_max, B[best], 0.0)
