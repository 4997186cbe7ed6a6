"""`communication`: the exact global maximiser of the sum rate (model §3.3)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sc3jax.loop.env import EnvState
from sc3jax.loop.scenario import Scenario
from sc3jax.schemes.rates import MAX_ENUMERATED_SENSORS, all_subsets, rate_fns, rising_branch
from sc3jax.schemes.registry import register

Array = jax.Array

#: Knots of the piecewise-linear R'_k on the rising branch, and exact Newton polish steps.
COMM_KNOTS = 8
COMM_NEWTON_STEPS = 2
#: The first knot lies this far into [b0, pk] on the geometric scale, not at b0: the onset
#: is where the clamped rate crosses 0, so R there is float32 rounding noise and the
#: clamp's tie can halve the slope (jnp.clip's derivative at a tie is ½) — a wrong maximum
#: of R' that `cummin` then spreads over every knot (seen in float32, one state at a
#: time: up to 8 % of the sum rate lost in 4 % of the states at K = 3).
COMM_ONSET_OFFSET = 1e-3


def _active_sets(snr: Array) -> Array:
    """Candidate active sets (S, K) for `communication`.

    K ≤ MAX_ENUMERATED_SENSORS: all 2^K − 1 non-empty sets (exact). Larger K: the K sets
    "the m strongest sensors" (ranked by |h_k|² p_k), m = 1..K — exact whenever R_k(B) is
    increasing in the SNR at fixed B, which holds except in the sub-bit regime (D_k < 1 bit)
    where the normal approximation is clamped to Shannon capacity.
    """
    K = snr.shape[-1]
    if K <= MAX_ENUMERATED_SENSORS:
        return jnp.asarray(all_subsets(K))
    idx = jnp.arange(K)
    stronger = (snr[None, :] > snr[:, None]) | (
        (snr[None, :] == snr[:, None]) & (idx[None] < idx[:, None])
    )
    rank = jnp.sum(stronger, axis=1)  # 0 for the strongest sensor
    return rank[None, :] <= idx[:, None]


@register("communication")
def communication(key: Array, state: EnvState, scenario: Scenario) -> Array:
    """Maximise Σ_k R_k(B_k) s.t. B_k ≥ 0, Σ_k B_k ≤ B_max, globally (model §3.3).

    R_k is the finite-blocklength rate (model §1.3). It is 0 up to an onset b0_k, then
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
      1. per sensor, b0 and pk by a geometric scan plus bisection (`rates.rising_branch`);
      2. R'_k tabulated at COMM_KNOTS geometric knots on [b0, pk] (the first just inside
         the onset, COMM_ONSET_OFFSET) and interpolated
         piecewise-linearly; its inverse B_k(λ) is then piecewise-linear too, and so is
         F_A(λ) = Σ_{k∈A} B_k(λ). For every A at once, F_A is evaluated at all knot values
         λ and F_A(λ) = B_max is solved exactly between the bracketing knots (this is the
         multiplier bisection, done in closed form; no sort). A set that fits below its
         peaks (Σ pk ≤ B_max) takes the peaks; one with Σ b0 > B_max is infeasible;
      3. COMM_NEWTON_STEPS Newton steps on the exact KKT system (R'_k(B_k) = λ,
         Σ B_k = B_max, box [b0, pk]) per set, each kept only if it raises the exact sum rate;
      4. the set with the largest exact sum rate wins.
    Measured on 6000 paper-scenario states (20/50/100 kHz, float64, after three unequal
    splits): relative gap to a 512-knot reference ≤ 4e-14 (≤ 1e-4 without the Newton
    polish); in float32 one state at a time, stable under a 1e-6 change of |h|² (tested);
    against brute-force grids for K = 2, 3 it is never worse than the grid optimum.
    Active sets: all of them for K ≤ MAX_ENUMERATED_SENSORS, else SNR-ranked prefixes
    (`_active_sets`). Deterministic (ignores `key`).
    """
    s = scenario
    K, dt, B_max = s.num_sensors, state.h2.dtype, s.B_max
    rate, slope = rate_fns(state, s)

    def curvature(B: Array) -> tuple[Array, Array]:  # (R', R'')
        return jax.jvp(lambda b: slope(b)[1], (B,), (jnp.ones_like(B),))

    b0, pk = rising_branch(rate, slope, B_max, K, dt)
    u = jnp.linspace(COMM_ONSET_OFFSET, 1.0, COMM_KNOTS, dtype=dt)[:, None]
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
