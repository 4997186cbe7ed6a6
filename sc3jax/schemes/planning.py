"""Shared pieces of the planners `greedy`, `mpc` and `prescient` (model §3.4, §3.8, §3.9).

Both minimise a sum of expected costs Σ_t tr(M P_t) over a sequence of allocations,
through the covariance recursion of the Kalman filter (model §1.6, §1.9, §1.12):

    P_t = P − P Cᵀ (I + Π Y)⁻¹ Π C P,  Y = C P Cᵀ,  Π = diag(π(B_t)),
    P_{t+1|t} = Φ P_t Φᵀ + V.

This is `env.posterior_cov` written without √π, so reverse-mode gradients are finite at
π_k = 0. Allocations are shares W on the simplex (one row per cycle), B = min(B_max W, pk)
with pk each sensor's rate peak (no loss: the cost is non-increasing in every rate, and
the rate falls past its peak; see `greedy`), optimised by backtracking exponentiated-
gradient (mirror) descent as in `greedy`, vectorised over the starts.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from sc3jax.loop import control, env
from sc3jax.loop.control import solve
from sc3jax.loop.scenario import Scenario
from sc3jax.schemes.rates import MAX_ENUMERATED_SENSORS, all_subsets

Array = jax.Array

#: Bandwidths below this fraction of B_max count as zero: a float32 rate at a near-zero
#: bandwidth overflows γ, and no rate exists there anyway (model §3.4).
ZERO_SHARE = 1e-6
#: Initial step η₀ of the mirror descent, and its factors after an accepted / rejected step.
DESCENT_STEP = 1.0
DESCENT_STEP_UP, DESCENT_STEP_DOWN = 1.5, 0.5


def posterior(P: Array, xhat: Array, h2: Array, B: Array, scenario: Scenario) -> Array:
    """P_t after allocating B (K,) on the channel h2 with the prior (x̂, P) (model §1.6):
    the K×K form above, or the filter's n×n square-root information form for K > n."""
    s = scenario
    _, pi = env.rate_precision(B, h2, env.signal_variance(xhat, P, s), s)
    if control.use_information_form(s.C):  # n×n work for K > n sensors
        return control.information_posterior(P, s.C, pi)
    CP = matmul(s.C, P)
    eye = jnp.eye(s.num_sensors, dtype=P.dtype)
    gain = solve(eye + pi[:, None] * matmul(CP, s.C.T), pi[:, None] * CP)
    return control.symmetrize(P - matmul(CP.T, gain))


def matmul(A: Array, B: Array) -> Array:
    """A @ B as a broadcast product and sum: the planners vmap these tiny products over
    starts, paths and episodes, where XLA's batched dot costs ~3x the fused elementwise
    form on CPU (measured on the 4×4 paper system, forward and backward)."""
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)


def predict(P_post: Array, scenario: Scenario) -> Array:
    """P_{t+1|t} = Φ P_t Φᵀ + V (model §1.9)."""
    Phi = scenario.Phi
    return control.symmetrize(matmul(matmul(Phi, P_post), Phi.T) + scenario.V)


def expected_cost(P_post: Array, scenario: Scenario) -> Array:
    """tr(M P_t) (model §1.12), elementwise (M and P_t are symmetric)."""
    return jnp.sum(scenario.M * P_post)


def sequence_cost(
    B: Array, h2: Array, P: Array, xhat: Array, scenario: Scenario
) -> tuple[Array, Array]:
    """Σ_t tr(M P_t) over the cycles of B, h2 (T, K) from the prior P, and the last P_{t+1|t}.

    The estimate x̂ only enters the `second_moment` signal variance; it is held fixed.
    """

    def cycle(P: Array, inputs: tuple[Array, Array]) -> tuple[Array, Array]:
        B_t, h2_t = inputs
        P_post = posterior(P, xhat, h2_t, B_t, scenario)
        return predict(P_post, scenario), expected_cost(P_post, scenario)

    P_last, costs = jax.lax.scan(cycle, P, (B, h2))
    return jnp.sum(costs), P_last


def share_bandwidth(W: Array, peak: Array, B_max: Array) -> Array:
    """B = min(B_max W, pk), with shares below ZERO_SHARE of B_max set to 0 (see `greedy`)."""
    B = jnp.minimum(B_max * W, peak)
    return jnp.where(B > ZERO_SHARE * B_max, B, 0.0)


def bandwidth_shares(B: Array) -> Array:
    """Shares W = B / Σ B per row (the equal split for an all-zero row); share_bandwidth(W)
    gives every sensor at least its B (up to its peak), so the cost can only fall."""
    total = jnp.sum(B, axis=-1, keepdims=True)
    K = B.shape[-1]
    return jnp.where(total > 0, B / jnp.where(total > 0, total, 1.0), 1.0 / K)


def subset_corners(K: int) -> np.ndarray:
    """Shares (n, K): the equal split over each subset of sensors (K ≤ 6: every non-empty
    subset; larger K: all, all but one, each single sensor and each pair)."""
    if K <= MAX_ENUMERATED_SENSORS:
        sets = all_subsets(K, min_size=1).astype(float)
    else:
        eye = np.eye(K)
        pairs = [eye[i] + eye[j] for i in range(K) for j in range(i + 1, K)]
        sets = np.concatenate([np.ones((1, K)), 1 - eye, eye, np.array(pairs)])
    return sets / sets.sum(axis=1, keepdims=True)


def mirror_descent(
    value_and_grad: Callable[[Array], tuple[Array, Array]], W0: Array, iterations: int
) -> tuple[Array, Array]:
    """Backtracking exponentiated-gradient descent from the starts W0 (n, ..., K).

    Each row (last axis) of a start is a point of the simplex. A step is
    W ← W ⊙ exp(−η ĝ), each row renormalised, with ĝ the gradient scaled to max |ĝ| = 1
    per row; a step that does not lower the cost is rejected and η halved, an accepted one
    grows η by 1.5 (per start, as in `greedy`). Never increases any start's cost.

    Args:
      value_and_grad: W (n, ..., K) -> (cost (n,), gradient like W).
      W0: the starts.
      iterations: steps per start.

    Returns:
      (W, cost) after the descent.
    """
    axes = tuple(range(1, W0.ndim))

    def step(_: int, carry: tuple[Array, ...]) -> tuple[Array, ...]:
        W, f, g, eta = carry
        g_hat = g / (jnp.max(jnp.abs(g), axis=-1, keepdims=True) + 1e-30)
        W_new = W * jnp.exp(-jnp.expand_dims(eta, axes) * g_hat)
        W_new = W_new / jnp.sum(W_new, axis=-1, keepdims=True)
        f_new, g_new = value_and_grad(W_new)
        ok = f_new < f  # NaN is never accepted
        keep = jnp.expand_dims(ok, axes)
        eta = jnp.where(ok, eta * DESCENT_STEP_UP, eta * DESCENT_STEP_DOWN)
        return jnp.where(keep, W_new, W), jnp.where(ok, f_new, f), jnp.where(keep, g_new, g), eta

    eta0 = jnp.full(W0.shape[:1], DESCENT_STEP, W0.dtype)
    W, f, _, _ = jax.lax.fori_loop(0, iterations, step, (W0, *value_and_grad(W0), eta0))
    return W, f


def nan_last(f: Array) -> Array:
    """Costs with NaN replaced by +inf, so that argmin / argsort never pick a NaN."""
    return jnp.where(jnp.isnan(f), jnp.inf, f)


def batched_value_and_grad(
    objective: Callable[[Array], Array],
) -> Callable[[Array], tuple[Array, Array]]:
    """objective(W) -> scalar, as W (n, ...) -> (costs (n,), gradients); NaN-free gradients
    (a NaN gradient entry becomes 0, so the step it would poison is merely smaller)."""

    def one(W: Array) -> tuple[Array, Array]:
        f, g = jax.value_and_grad(objective)(W)
        return f, jnp.where(jnp.isfinite(g), g, 0.0)

    return jax.vmap(one)
