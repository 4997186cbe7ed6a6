"""Bandwidth-allocation schemes (SPEC §3) behind one signature, and their registry.

Every scheme is a pure, jittable function

    scheme(key, state: EnvState, scenario: Scenario) -> B  (K,) in Hz

that uses only what the hub knows before it allocates: the channel
`state.h2` and the twin's prior (`state.xhat`, `state.P`). All but `full`
return B_k ≥ 0 with Σ_k B_k ≤ B_max.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sc3jax import channel, env
from sc3jax.env import EnvState, Observation, action_to_bandwidth, observe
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


# --- communication: global maximisation of the sum rate (SPEC §3) -------------------------

#: Geometric scan of each rate curve on [1e-4, 1]·B_max (brackets its onset and peak).
COMM_SCAN_POINTS = 48
#: Bisection steps for the onset and the peak (each bracket is one scan cell, ~21% wide).
COMM_BISECTIONS = 24
#: Knots of the piecewise-linear R'_k on the rising branch, and exact Newton polish steps.
COMM_KNOTS = 8
COMM_NEWTON_STEPS = 2
#: Up to this many sensors every active set is enumerated; above it, only SNR-ranked prefixes.
MAX_ENUMERATED_SENSORS = 6


def _all_subsets(K: int, min_size: int = 1) -> np.ndarray:
    """Indicator rows (S, K) of every subset of {0..K-1} with at least `min_size` members."""
    rows = [[(i >> k) & 1 for k in range(K)] for i in range(1, 2**K)]
    return np.array([r for r in rows if sum(r) >= min_size], dtype=bool)


def _active_sets(snr: Array) -> Array:
    """Candidate active sets (S, K) for `communication`.

    K ≤ MAX_ENUMERATED_SENSORS: all 2^K − 1 non-empty sets (exact). Larger K: the K sets
    "the m strongest sensors" (ranked by |h_k|² p_k), m = 1..K — exact whenever R_k(B) is
    increasing in the SNR at fixed B, which holds except in the sub-bit regime (D_k < 1 bit)
    where the normal approximation is clamped to Shannon capacity.
    """
    K = snr.shape[-1]
    if K <= MAX_ENUMERATED_SENSORS:
        return jnp.asarray(_all_subsets(K))
    idx = jnp.arange(K)
    stronger = (snr[None, :] > snr[:, None]) | (
        (snr[None, :] == snr[:, None]) & (idx[None] < idx[:, None])
    )
    rank = jnp.sum(stronger, axis=1)  # 0 for the strongest sensor
    return rank[None, :] <= idx[:, None]


def _rate_fns(
    state: EnvState, scenario: Scenario
) -> tuple[Callable[[Array], Array], Callable[[Array], tuple[Array, Array]]]:
    """B (..., K) -> R_k(B_k) (SPEC §1.3), and B -> (R, R') elementwise (forward mode)."""
    s = scenario

    def rate(B: Array) -> Array:
        return channel.fbl_rate(B, state.h2, s.p, s.N0, s.T, s.eps)

    def slope(B: Array) -> tuple[Array, Array]:
        return jax.jvp(rate, (B,), (jnp.ones_like(B),))

    return rate, slope


def _rising_branch(
    rate: Callable[[Array], Array],
    slope: Callable[[Array], tuple[Array, Array]],
    B_max: Array,
    K: int,
    dtype: Any,
) -> tuple[Array, Array]:
    """Onset b0_k (first B with R_k > 0) and peak pk_k (argmax of R_k on [0, B_max]), each (K,).

    A geometric scan brackets both to one cell; bisection on the sign of R (onset) and of
    R' (peak) refines them. Sensors with R_k ≡ 0 on the scan get b0 = pk = 2 B_max, so that
    every active set containing them is infeasible.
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
    return jnp.where(alive, b0, 2 * B_max), jnp.where(alive, pk, 2 * B_max)


def communication(key: Array, state: EnvState, scenario: Scenario) -> Array:
    """Maximise Σ_k R_k(B_k) s.t. B_k ≥ 0, Σ_k B_k ≤ B_max, globally (SPEC §3 `communication`).

    R_k is the finite-blocklength rate (SPEC §1.3). It is 0 up to an onset b0_k, then
    rises, concavely, to a peak pk_k (pk_k = B_max while still rising; weak channels fall
    again past it). At an optimum every sensor is either off (B_k = 0: a bandwidth below its
    onset or past its peak can be moved at no loss) or on its rising branch [b0_k, pk_k].
    Concavity on that branch was checked numerically in float64 for every channel energy
    |h|²pT/N0 in [1e-3, 1e9] (the rate is a function of B·T and this energy only): chord
    slopes never increase by more than 1e-8 relative. The branch is the whole useful part
    of the curve as long as B_max·T < 306 (beyond, the log2(BT)/(2T) term can make a weak
    curve rise again above its first peak; the scheme stays feasible there but may then miss
    the second rise).

    Method, exact for a fixed active set A (a concave problem, KKT = equal marginal rates):
      1. per sensor, b0 and pk by a geometric scan plus bisection (`_rising_branch`);
      2. R'_k tabulated at COMM_KNOTS geometric knots on [b0, pk] and interpolated
         piecewise-linearly; its inverse B_k(λ) is then piecewise-linear too, and so is
         F_A(λ) = Σ_{k∈A} B_k(λ). For every A at once, F_A is evaluated at all knot values
         λ and F_A(λ) = B_max is solved exactly between the bracketing knots (this is the
         multiplier bisection, done in closed form; no sort). A set that fits below its
         peaks (Σ pk ≤ B_max) takes the peaks; one with Σ b0 > B_max is infeasible;
      3. COMM_NEWTON_STEPS Newton steps on the exact KKT system (R'_k(B_k) = λ,
         Σ B_k = B_max, box [b0, pk]) per set, each kept only if it raises the exact sum rate;
      4. the set with the largest exact sum rate wins.
    Measured on 6000 paper-scenario states (20/50/100 kHz, float64): relative gap to a
    512-knot reference ≤ 6e-14 (≤ 1e-4 without the Newton polish); against brute-force
    grids for K = 2, 3 it is never worse than the grid optimum.
    Active sets: all of them for K ≤ MAX_ENUMERATED_SENSORS, else SNR-ranked prefixes
    (`_active_sets`). Deterministic (ignores `key`).
    """
    s = scenario
    K, dt, B_max = s.num_sensors, state.h2.dtype, s.B_max
    rate, slope = _rate_fns(state, s)

    def curvature(B: Array) -> tuple[Array, Array]:  # (R', R'')
        return jax.jvp(lambda b: slope(b)[1], (B,), (jnp.ones_like(B),))

    b0, pk = _rising_branch(rate, slope, B_max, K, dt)
    u = jnp.linspace(0.0, 1.0, COMM_KNOTS, dtype=dt)[:, None]
    x = b0 * (pk / b0) ** u  # (G, K) knots, geometric
    d = jax.lax.cummin(slope(x)[1], axis=0)  # R'(x), made non-increasing
    inverse = jax.vmap(jnp.interp, in_axes=(None, 1, 1), out_axes=-1)  # λ -> B_k(λ), (..., K)
    lam_c = d.reshape(-1)
    sets = _active_sets(state.h2 * s.p)
    on = sets.astype(dt)
    F = inverse(lam_c, d[::-1], x[::-1]) @ on.T  # (G·K, S): F_A at every knot value
    ge = F >= B_max
    lam_lo = jnp.max(jnp.where(ge, lam_c[:, None], -jnp.inf), axis=0)
    F_lo = jnp.min(jnp.where(ge, F, jnp.inf), axis=0)
    lam_hi = jnp.min(jnp.where(ge, jnp.inf, lam_c[:, None]), axis=0)
    F_hi = jnp.max(jnp.where(ge, -jnp.inf, F), axis=0)
    w = jnp.clip((F_lo - B_max) / jnp.where(F_lo > F_hi, F_lo - F_hi, 1.0), 0.0, 1.0)
    lam = jnp.where(jnp.isfinite(lam_hi), lam_lo + w * (lam_hi - lam_lo), lam_lo)
    binding = on @ pk > B_max
    B = jnp.where(sets, jnp.where(binding[:, None], inverse(lam, d[::-1], x[::-1]), pk), 0.0)
    lo, hi = jnp.where(sets, b0, 0.0), jnp.where(sets, pk, 0.0)

    def fit(B: Array) -> Array:
        return B * jnp.minimum(1.0, B_max / jnp.maximum(jnp.sum(B, axis=-1, keepdims=True), 1e-30))

    B = fit(B)
    value = jnp.sum(rate(B), axis=-1)
    for _ in range(COMM_NEWTON_STEPS):
        g, H = curvature(B)
        free = sets & (B > lo) & (B < hi) & (H < 0)
        inv_H = jnp.where(free, 1.0 / jnp.where(free, H, -1.0), 0.0)
        sum_inv_H = jnp.minimum(jnp.sum(inv_H, axis=-1, keepdims=True), -1e-30)
        lam_n = (
            B_max - jnp.sum(B, -1, keepdims=True) + jnp.sum(g * inv_H, -1, keepdims=True)
        ) / sum_inv_H
        lam_n = jnp.where(binding[:, None], lam_n, 0.0)
        B_n = fit(jnp.clip(B + (lam_n - g) * inv_H, lo, hi))
        v_n = jnp.sum(rate(B_n), axis=-1)
        better = v_n > value
        B, value = jnp.where(better[:, None], B_n, B), jnp.where(better, v_n, value)
    value = jnp.where(on @ b0 <= B_max, value, -jnp.inf)
    best = jnp.argmax(value)
    return jnp.where(jnp.isfinite(value[best]), B[best], 0.0)


# --- greedy: minimise the next-cycle expected cost tr(M P_t(B)) (SPEC §1, §3) --------------

#: Backtracking exponentiated-gradient iterations per start, initial step, step factors.
GREEDY_ITERATIONS = 15
GREEDY_STEP = 1.0
GREEDY_STEP_UP, GREEDY_STEP_DOWN = 1.5, 0.5
#: Fixed pseudo-random interior starts (Dirichlet(1), NumPy seed 0).
GREEDY_RANDOM_STARTS = 4


def _greedy_starts(K: int) -> np.ndarray:
    """Moving starts (n, K): shares on the simplex.

    The equal split over every set of ≥ 2 sensors (K ≤ MAX_ENUMERATED_SENSORS; for larger K
    over all, all-but-one and all-but-two sensors) and GREEDY_RANDOM_STARTS fixed interior
    points. Exponentiated gradient keeps a zero share at zero, so the set starts are what
    explore "switch these sensors off"; single-sensor vertices are evaluated, not moved.
    """
    if K <= MAX_ENUMERATED_SENSORS:
        sets = _all_subsets(K, min_size=2).astype(float)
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
    """tr(M P_t(B)) and its gradient in B, for a batch of allocations B (n, K) (SPEC §1).

    Same value as `jnp.trace(M @ env.posterior_cov(B, state, scenario))` (tested), written
    for speed with K×K quantities only: with D = diag(√π(B)), G = C P C^T, H = C P M P C^T
    and S = I + D G D (⪰ I, factored by an unrolled Cholesky),

        tr(M P_t) = tr(M P) − tr(S^{-1} D H D),
        ∂/∂π_k tr(M P_t) = −c_k^T P_t M P_t c_k = −(E H E^T)_kk,  E = I − G D S^{-1} D,

    (C P_t = E C P), times dπ_k/dB_k (forward mode, elementwise). The gradient is finite at
    π_k = 0, where autodiff through √π is not. Shares below 1e-6 B_max count as zero (a
    float32 rate at a near-zero bandwidth overflows γ; no rate exists there anyway).
    """
    s = scenario
    K = s.num_sensors
    sv = env.signal_variance(state.xhat, state.P, s)
    G = s.C @ state.P @ s.C.T
    H = s.C @ state.P @ s.M @ state.P @ s.C.T
    base = jnp.trace(s.M @ state.P)

    def precision(B: Array) -> Array:
        B = jnp.where(B > 1e-6 * s.B_max, B, 0.0)
        D = channel.throughput_bits(channel.fbl_rate(B, state.h2, s.p, s.N0, s.T, s.eps), s.T)
        lam = channel.distortion_precision(D, s.rho, sv)
        return channel.total_noise_precision(lam, s.sigma_w2)

    def reduction(pi: Array, with_grad: bool) -> tuple[Array, Array | None]:
        d = [jnp.sqrt(pi[..., i]) for i in range(K)]
        eye = lambda i, j: 1.0 if i == j else 0.0  # noqa: E731
        L: list[list[Any]] = [[0.0] * K for _ in range(K)]  # S = L L^T, unrolled
        for j in range(K):
            L[j][j] = jnp.sqrt(1.0 + d[j] ** 2 * G[j, j] - sum(L[j][k] ** 2 for k in range(j)))
            for i in range(j + 1, K):
                S_ij = d[i] * G[i, j] * d[j]
                L[i][j] = (S_ij - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
        U: list[list[Any]] = [[0.0] * K for _ in range(K)]  # L^{-1} D
        for c in range(K):
            for i in range(c, K):
                rhs = d[c] if i == c else 0.0
                U[i][c] = (rhs - sum(L[i][k] * U[k][c] for k in range(c, i))) / L[i][i]
        V: list[list[Any]] = [[0.0] * K for _ in range(K)]  # L^{-T} U = S^{-1} D
        for c in range(K):
            for i in reversed(range(K)):
                V[i][c] = (U[i][c] - sum(L[k][i] * V[k][c] for k in range(i + 1, K))) / L[i][i]
        red = sum(d[i] * V[i][j] * H[j, i] for i in range(K) for j in range(K))
        if not with_grad:
            return red, None
        E = [[eye(k, j) - sum(G[k, a] * d[a] * V[a][j] for a in range(K)) for j in range(K)]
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


def greedy(key: Array, state: EnvState, scenario: Scenario) -> Array:
    """Minimise the next-cycle expected cost tr(M P_t(B)) over Σ B ≤ B_max (SPEC §3 `greedy`).

    Spending more never hurts up to each sensor's rate peak pk_k (the argmax of R_k on
    [0, B_max], from `_rising_branch`) and never helps past it: tr(M P_t) is non-increasing
    in every π_k, hence in every R_k, and R_k(min(B_k, pk_k)) ≥ R_k(B_k). So B = min(B_max w,
    pk) with shares w on the simplex Δ^{K-1} covers Σ B ≤ B_max without loss (budget is left
    unspent exactly when a sensor is capped at its peak).
    Non-convex (rates are 0 below an onset), so: multistart exponentiated-gradient (mirror)
    descent on w, vectorised over the starts of `_greedy_starts`. Each step is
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
    s = scenario
    K, dt = s.num_sensors, state.h2.dtype
    value, value_and_grad = expected_cost_fn(state, s)
    _, pk = _rising_branch(*_rate_fns(state, s), s.B_max, K, dt)

    def bandwidth(W: Array) -> Array:
        return jnp.minimum(s.B_max * W, pk)

    def share_grad(W: Array) -> tuple[Array, Array]:
        f, g = value_and_grad(bandwidth(W))
        return f, jnp.where(s.B_max * W < pk, g * s.B_max, 0.0)

    def step(_: int, c: tuple[Array, ...]) -> tuple[Array, ...]:
        W, f, g, eta = c
        g_hat = g / (jnp.max(jnp.abs(g), axis=1, keepdims=True) + 1e-30)
        W_new = W * jnp.exp(-eta[:, None] * g_hat)
        W_new = W_new / jnp.sum(W_new, axis=1, keepdims=True)
        f_new, g_new = share_grad(W_new)
        ok = f_new < f
        eta = jnp.where(ok, eta * GREEDY_STEP_UP, eta * GREEDY_STEP_DOWN)
        return (
            jnp.where(ok[:, None], W_new, W),
            jnp.where(ok, f_new, f),
            jnp.where(ok[:, None], g_new, g),
            eta,
        )

    W0 = jnp.asarray(_greedy_starts(K), dt)
    eta0 = jnp.full((W0.shape[0],), GREEDY_STEP, dt)
    W, f, _, _ = jax.lax.fori_loop(0, GREEDY_ITERATIONS, step, (W0, *share_grad(W0), eta0))
    fixed = bandwidth(jnp.concatenate([jnp.full((1, K), 1.0 / K, dt), jnp.eye(K, dtype=dt)]))
    B = jnp.concatenate([fixed, bandwidth(W)])  # equal first: it wins ties (and all-NaN)
    f = jnp.concatenate([value(fixed), f])
    best = jnp.argmin(jnp.where(jnp.isnan(f), jnp.inf, f))
    return jnp.where(B[best] > 1e-6 * s.B_max, B[best], 0.0)


SCHEMES: dict[str, Scheme] = {
    "equal": equal,
    "sensing": sensing,
    "communication": communication,
    "greedy": greedy,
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


def policy_scheme(actor: Callable[[Observation], Array]) -> Scheme:
    """A trained actor (obs -> action in [−1, 1]^K) as a scheme: B = the paper's action map
    (eq. B_k) of the actor's action on the hub's observation (SPEC §3 `drl`)."""

    def scheme(key: Array, state: EnvState, scenario: Scenario) -> Array:
        action = actor(observe(state, scenario))
        return action_to_bandwidth(action, scenario.B_max)

    return scheme


def schedule_to_bandwidth(mask: Array, B_max: Array) -> Array:
    """Transmission schedule → bandwidths (SPEC §3 `scheduling`): the sensors with
    mask_k > 0.5 split B_max equally, the others get 0; none scheduled → B = 0 for all
    (no transmission this cycle). `mask` (..., K); leading axes are kept."""
    active = (mask > 0.5).astype(jnp.result_type(mask, float))
    n = jnp.sum(active, axis=-1, keepdims=True)
    return active * (B_max / jnp.maximum(n, 1.0))


def schedule_scheme(actor: Callable[[Observation], Array]) -> Scheme:
    """A trained scheduling actor (obs -> 0/1 mask (K,)) as a scheme: B =
    `schedule_to_bandwidth` of the actor's mask on the hub's observation."""

    def scheme(key: Array, state: EnvState, scenario: Scenario) -> Array:
        return schedule_to_bandwidth(actor(observe(state, scenario)), scenario.B_max)

    return scheme
