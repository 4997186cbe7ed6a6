"""The SC3 closed loop as a pure, jittable environment (SPEC §1; paper §II, §III-B).

    state, obs = reset(key, scenario)
    state, obs, reward, done, info = step(key, state, action, scenario)

`step` maps the agent's action to bandwidths (paper eq. B_k) and calls
`step_bandwidth`, which any allocation rule can drive directly. Neither
auto-resets: trainers do (`step_autoreset`), the evaluator runs the full
horizon and reads the sticky `diverged` flag instead.

Randomness: one key per call. Within a step the key is split the same way
whatever the allocation, so two schemes fed the same keys see the same
initial states, channels and noises (common random numbers).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from sc3jax import channel, control
from sc3jax.scenario import Scenario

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


class Observation(NamedTuple):
    """o_t = {h, x̂, P} as the three groups of the three-path network (paper eq. observation).

    channel: SNR at an equal share B_max/K in dB, divided by 20 (≈1 at 20 dB),
        floored at −100 dB;
    xhat: x̂_{t|t-1} as it is;
    cov: upper triangle (row-major, with the diagonal) of P_{t|t-1}, log-scaled
        elementwise as sign(P) log(1 + |P|).
    """

    channel: Array
    xhat: Array
    cov: Array


def cov_sqrt(A: Array) -> Array:
    """Symmetric square root of a PSD matrix (safe for singular covariances)."""
    w, U = jnp.linalg.eigh(A)
    return U * jnp.sqrt(jnp.maximum(w, 0.0))[None, :]


def action_to_bandwidth(action: Array, B_max: Array) -> Array:
    """B_k = (a_k + 1) / Σ_i (a_i + 1) · B_max, a clipped to [−1, 1]; equal split if Σ = 0
    (paper eq. B_k, SPEC §1.2)."""
    w = jnp.clip(action, -1.0, 1.0) + 1.0
    total = jnp.sum(w, axis=-1, keepdims=True)
    K = action.shape[-1]
    share = jnp.where(total > 0, w / jnp.where(total > 0, total, 1.0), 1.0 / K)
    return share * B_max


def signal_variance(xhat: Array, P: Array, scenario: Scenario) -> Array:
    """σ_y,k² of the coded reading (SPEC §1.4, `scenario.signal_variance`)."""
    C = scenario.C
    second = P + jnp.outer(xhat, xhat) if scenario.signal_variance == "second_moment" else P
    return jnp.einsum("kn,nm,km->k", C, second, C) + scenario.sigma_w2


def observe(state: EnvState, scenario: Scenario) -> Observation:
    K = scenario.num_sensors
    snr_equal = state.h2 * scenario.p * K / (scenario.B_max * scenario.N0)
    snr_db = 10 * jnp.log10(jnp.maximum(snr_equal, 1e-10))
    iu = jnp.triu_indices(scenario.num_states)
    Pu = state.P[iu]
    return Observation(snr_db / 20.0, state.xhat, jnp.sign(Pu) * jnp.log1p(jnp.abs(Pu)))


def observation_sizes(scenario: Scenario) -> tuple[int, int, int]:
    n = scenario.num_states
    return scenario.num_sensors, n, n * (n + 1) // 2


def reset(key: Array, scenario: Scenario) -> tuple[EnvState, Observation]:
    """x_1 ~ N(0, P1), x̂ = 0, P = P1, a fresh channel draw (SPEC §1)."""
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
    """Throughput D_k (bits) and total-noise precision π_k for bandwidths B (SPEC §1.3–1.4)."""
    s = scenario
    D = channel.throughput_bits(channel.fbl_rate(B, state.h2, s.p, s.N0, s.T, s.eps), s.T)
    lam = channel.distortion_precision(D, s.rho, signal_variance(state.xhat, state.P, s))
    return D, channel.total_noise_precision(lam, s.sigma_w2)


def posterior_cov(B: Array, state: EnvState, scenario: Scenario) -> Array:
    """P_t after allocating B in `state` (no randomness): what `greedy` optimises."""
    _, pi = link_precision(B, state, scenario)
    Kw, Cw = control.kalman_gain_whitened(state.P, scenario.C, pi)
    I_KC = jnp.eye(scenario.num_states, dtype=state.P.dtype) - Kw @ Cw
    return control.symmetrize(I_KC @ state.P @ I_KC.T + Kw @ Kw.T)


def step_bandwidth(
    key: Array, state: EnvState, B: Array, scenario: Scenario
) -> tuple[EnvState, Observation, Array, Array, dict[str, Any]]:
    """One control cycle (SPEC §1 steps 3–9) with the bandwidths B (K,) given.

    The reading of sensor k reaches the filter as a whitened innovation
    √π_k (c_k^T (x − x̂) + w_k + n_k) = √π_k c_k^T (x − x̂) + z_k, z_k ~ N(0, 1),
    which is exact in distribution and finite even when π_k = 0 (then the
    Kalman gain of that sensor is exactly zero).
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


def step(
    key: Array, state: EnvState, action: Array, scenario: Scenario
) -> tuple[EnvState, Observation, Array, Array, dict[str, Any]]:
    """One cycle driven by the agent's raw action a ∈ R^K (clipped to [−1, 1])."""
    return step_bandwidth(key, state, action_to_bandwidth(action, scenario.B_max), scenario)


def step_bandwidth_autoreset(
    key: Array, state: EnvState, B: Array, scenario: Scenario
) -> tuple[EnvState, Observation, Array, Array, dict[str, Any]]:
    """`step_bandwidth`, then a fresh `reset` where the episode ended (for trainers).

    The returned obs/state are the next episode's first ones where done; the
    pre-reset observation is in info["final_obs"] (needed to bootstrap the
    value at truncation).
    """
    k_step, k_reset = jax.random.split(key)
    next_state, obs, reward, done, info = step_bandwidth(k_step, state, B, scenario)
    reset_state, reset_obs = reset(k_reset, scenario)
    pick = lambda a, b: jnp.where(done, a, b)  # noqa: E731
    info = {**info, "final_obs": obs}
    return (
        jax.tree.map(pick, reset_state, next_state),
        jax.tree.map(pick, reset_obs, obs),
        reward,
        done,
        info,
    )


def step_autoreset(
    key: Array, state: EnvState, action: Array, scenario: Scenario
) -> tuple[EnvState, Observation, Array, Array, dict[str, Any]]:
    """`step` with auto-reset (see `step_bandwidth_autoreset`)."""
    B = action_to_bandwidth(action, scenario.B_max)
    return step_bandwidth_autoreset(key, state, B, scenario)
