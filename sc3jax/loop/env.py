"""The SC3 closed loop as a pure, jittable environment (model §1; paper §II, §III-B).

    state, obs = reset(key, scenario)
    state, obs, reward, done, info = step_bandwidth(key, state, B, scenario)

`step_bandwidth` is the one step of the loop: it takes bandwidths B (K,) in Hz,
so that every allocation rule can drive it. An agent's action map (allocation,
scheduling) and auto-reset are wrappers around it (`sc3jax.loop.wrappers`);
the evaluator runs the full horizon and reads the sticky `diverged` flag instead
of resetting (model §1.10).

Randomness (model §1.13): one key per call. Within a step the key is split the
same way whatever the allocation, so two schemes fed the same keys see the same
initial states, channels and noises (common random numbers).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from sc3jax.loop import channel, control
from sc3jax.loop.scenario import Scenario

Array = jax.Array


@struct.dataclass
class EnvState:
    """Physical state, the twin's prior, the current channel and episode counters."""

    x: Array  # (n,) true state x_t
    xhat: Array  # (n,) prior estimate x̂_{t|t-1}
    P: Array  # (n, n) prior covariance P_{t|t-1}
    h2: Array  # (K,) |h_{k,t}|², known to the hub before it allocates
    t: Array  # () cycles done in this episode
    unstable_count: Array  # () consecutive cycles with c_t > cost_threshold
    diverged: Array  # () bool: the early-termination rule was met at some point


#: The channel group is the equal-share SNR in dB divided by this, so that a typical
#: 20 dB link reads ≈ 1 (model §1.11).
CHANNEL_DB_SCALE = 20.0
#: Floor of the equal-share SNR (linear, = −100 dB): a deep fade stays finite in dB.
SNR_FLOOR = 1e-10


class Observation(NamedTuple):
    """o_t = {h, x̂, P} as the three groups of the three-path network (model §1.11).

    channel: SNR at an equal share B_max/K in dB, divided by `CHANNEL_DB_SCALE`
        (≈1 at 20 dB), floored at `SNR_FLOOR` (−100 dB);
    xhat: x̂_{t|t-1} as it is;
    cov: upper triangle (row-major, with the diagonal) of P_{t|t-1}, log-scaled
        elementwise as sign(P) log(1 + |P|).
    """

    channel: Array
    xhat: Array
    cov: Array


def cov_sqrt(A: Array) -> Array:
    """A square-root factor F = U diag(√w) of a PSD matrix A = U diag(w) Uᵀ, so F Fᵀ = A
    (safe for singular covariances: negative rounding of w is clipped to 0)."""
    w, U = jnp.linalg.eigh(A)
    return U * jnp.sqrt(jnp.maximum(w, 0.0))[None, :]


def signal_variance(xhat: Array, P: Array, scenario: Scenario) -> Array:
    """σ_y,k² of the coded reading (model §1.4, `scenario.signal_variance`)."""
    C = scenario.C
    second = P + jnp.outer(xhat, xhat) if scenario.signal_variance == "second_moment" else P
    return jnp.einsum("kn,nm,km->k", C, second, C) + scenario.sigma_w2


def observe(state: EnvState, scenario: Scenario) -> Observation:
    """The hub's observation o_t of `state` (model §1.11); leading axes are not supported."""
    K = scenario.num_sensors
    snr_equal = state.h2 * scenario.p * K / (scenario.B_max * scenario.N0)
    snr_db = 10 * jnp.log10(jnp.maximum(snr_equal, SNR_FLOOR))
    iu = jnp.triu_indices(scenario.num_states)
    Pu = state.P[iu]
    channel_group = snr_db / CHANNEL_DB_SCALE
    return Observation(channel_group, state.xhat, jnp.sign(Pu) * jnp.log1p(jnp.abs(Pu)))


def observation_sizes(scenario: Scenario) -> tuple[int, int, int]:
    """Sizes (K, n, n(n+1)/2) of the observation groups (channel, xhat, cov)."""
    n = scenario.num_states
    return scenario.num_sensors, n, n * (n + 1) // 2


def reset(key: Array, scenario: Scenario) -> tuple[EnvState, Observation]:
    """Start an episode: x_1 ~ N(0, P1), x̂ = 0, P = P1, a fresh channel draw (model §1.10).

    Args:
      key: PRNG key of the episode start.
      scenario: the loop's fixed quantities.

    Returns:
      (state, obs): the first `EnvState` and its observation.
    """
    k_x, k_h = jax.random.split(key)
    n = scenario.num_states
    x = cov_sqrt(scenario.P1) @ jax.random.normal(k_x, (n,), scenario.P1.dtype)
    state = EnvState(
        x=x,
        xhat=jnp.zeros_like(x),
        P=scenario.P1,
        h2=channel.draw_channel(k_h, scenario.g),
        t=jnp.zeros((), jnp.int32),
        unstable_count=jnp.zeros((), jnp.int32),
        diverged=jnp.zeros((), bool),
    )
    return state, observe(state, scenario)


def link_precision(B: Array, state: EnvState, scenario: Scenario) -> tuple[Array, Array]:
    """Throughput D_k (bits) and total-noise precision π_k for bandwidths B (model §1.3–1.4)."""
    return rate_precision(B, state.h2, signal_variance(state.xhat, state.P, scenario), scenario)


def rate_precision(
    B: Array, h2: Array, signal_var: Array, scenario: Scenario
) -> tuple[Array, Array]:
    """D_k (bits) and π_k for bandwidths B on channel h2 with signal variances σ²_y,k: the
    finite-blocklength rate, the distortion and the sensing noise (model §1.3–1.4)."""
    s = scenario
    D = channel.throughput_bits(channel.fbl_rate(B, h2, s.p, s.N0, s.T, s.eps), s.T)
    lam = channel.distortion_precision(D, s.rho, signal_var)
    return D, channel.total_noise_precision(lam, s.sigma_w2)


def posterior_cov(B: Array, state: EnvState, scenario: Scenario) -> Array:
    """P_t after allocating B in `state` (no randomness): what `greedy` optimises."""
    _, pi = link_precision(B, state, scenario)
    return control.posterior_covariance(state.P, scenario.C, pi)


def step_bandwidth(
    key: Array, state: EnvState, B: Array, scenario: Scenario
) -> tuple[EnvState, Observation, Array, Array, dict[str, Any]]:
    """One control cycle (model §1.3–1.9) with the bandwidths B (K,) given.

    The reading of sensor k reaches the filter as a whitened innovation
    √π_k (c_k^T (x − x̂) + w_k + n_k) = √π_k c_k^T (x − x̂) + z_k, z_k ~ N(0, 1),
    which is exact in distribution and finite even when π_k = 0 (then the
    Kalman gain of that sensor is exactly zero).

    Args:
      key: this cycle's key (split into measurement, process-noise and channel keys).
      state: the loop before the cycle (prior x̂_{t|t-1}, P_{t|t-1}, channel h2).
      B: bandwidths (K,) in Hz; any allocation rule's output.
      scenario: the loop's fixed quantities.

    Returns:
      (next_state, next_obs, reward, done, info): reward = −c_t (model §1.8), done =
      terminated | truncated (model §1.10); info holds cost, state_cost, input_cost,
      throughput (K,) bits, bandwidth (K,), expected_cost tr(M P_t) (model §1.12),
      terminated and truncated.
    """
    s = scenario
    k_meas, k_proc, k_chan = jax.random.split(key, 3)
    n, K = s.num_states, s.num_sensors
    D, pi = link_precision(B, state, s)
    z = jax.random.normal(k_meas, (K,), state.x.dtype)
    innovation_w = control.safe_sqrt(pi) * (s.C @ (state.x - state.xhat)) + z
    x_post, P_post = control.kalman_update(state.xhat, state.P, s.C, pi, innovation_w)
    u = -s.G @ x_post
    state_cost = state.x @ s.Q @ state.x
    input_cost = u @ s.R @ u
    cost = state_cost + input_cost
    v = cov_sqrt(s.V) @ jax.random.normal(k_proc, (n,), state.x.dtype)
    x_next = s.Phi @ state.x + s.Gamma @ u + v
    xhat_next, P_next = control.kalman_predict(x_post, P_post, u, s.Phi, s.Gamma, s.V)

    unstable = jnp.where(cost > s.cost_threshold, state.unstable_count + 1, 0)
    terminated = unstable >= s.unstable_steps
    t_next = state.t + 1
    truncated = (t_next >= s.horizon) & ~terminated
    new_state = EnvState(
        x=x_next,
        xhat=xhat_next,
        P=P_next,
        h2=channel.draw_channel(k_chan, s.g),
        t=t_next,
        unstable_count=unstable.astype(jnp.int32),
        diverged=state.diverged | terminated,
    )
    info = {
        "cost": cost,
        "state_cost": state_cost,
        "input_cost": input_cost,
        "throughput": D,
        "bandwidth": B,
        "expected_cost": jnp.trace(s.M @ P_post),
        "terminated": terminated,
        "truncated": truncated,
    }
    return new_state, observe(new_state, s), -cost, terminated | truncated, info
