"""A policy over sensor tokens: any number of sensors, one set of weights (model §6.4).

The paper's networks read the observation as three fixed-size groups (K SNRs, x̂, the
n(n+1)/2 entries of P), so a network trained for K sensors cannot allocate for another
K. Here each sensor is a token of features computed from the same observation and the
scenario's constants (what the hub knows), and one permutation-equivariant network maps
the set of tokens to one score per sensor:

    tokens = sensor_tokens(obs, scenario)   # SensorTokens(sensors (K, F), context, affinity)
    scores = networks.TokenActor(hidden).apply(params, tokens)   # (K,)

Sensor k's token (model §6.4): its equal-share SNR (the observation's channel entry); the
prior predictability of its reading c_kᵀ P c_k / σ²_y,k; at bandwidths s·B_max/K for the
shares s in `SHARES`, the fraction of tr(M P) that its reading alone would remove,

    δ_k(B) / tr(M P),  δ_k(B) = π_k(B) c_kᵀ P M P c_k / (1 + π_k(B) c_kᵀ P c_k),

(the rank-one Kalman update of sensor k alone, model §1.6, §1.12), with π_k(B) its total
noise precision at bandwidth B through the finite-blocklength rate and the distortion
(model §1.3–1.4): the token carries the shape of the sensor's rate curve (zero below
its onset, saturating past its peak) in units of what it is worth to the controller;
and the marginal worths: with every sensor at its equal share (posterior P_eq), the
change of tr(M P_t) when sensor k alone moves to the shares in `MARGINAL_SHARES` (the
same rank-one form from P_eq with precision change π_k(s) − π_k(1)), which says how
redundant sensor k is given the others. Each worth enters as a fraction and on a
signed log scale. The context is log(1 + tr(M P)).

The networks (`networks.TokenActor` for APG, `networks.TokenActorCritic` for PPO; deep
sets with a pooled context and affinity-weighted messages, Zaheer et al. 2017) map the
token set to one score z_k per sensor with weights that do not depend on K; permuting
the sensors permutes the scores. The agent maps scores to shares as every allocation
agent does (paper eq. B_k on a_k = tanh(z_k) for APG, on the clipped Gaussian mean for
PPO), which is a valid action for any K.

A residual token policy (APG's `prior`, model §6.4) starts from a causal scheme's
allocation w (`prior_shares`, e.g. greedy's, computed from the same observation): each
token also carries w_k (`with_prior`), and the shares are softmax(log max(w_k,
PRIOR_FLOOR) + z_k), so the untrained network (output layer zero) allocates what the
prior does and training learns a correction on top of it. A sampling prior (mpc) plans
on the paths of one fixed key every cycle, or on fresh paths each cycle, as mpc draws on
its own (`PRIOR_KEYS`): those of a key folded from the observed channel's bits (the policy
stays a deterministic function of its observation) or of the allocator's own cycle key.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from sc3jax.loop import env
from sc3jax.loop.env import EnvState, Observation
from sc3jax.loop.scenario import Scenario
from sc3jax.schemes import planning
from sc3jax.schemes.registry import get_scheme

Array = jax.Array

#: Bandwidths, as multiples of the equal share B_max/K, at which each token reads the
#: worth of its sensor's reading.
SHARES = (0.25, 0.5, 1.0, 2.0, 4.0)
#: The shares (all but the equal one) to which a sensor is moved, the others staying at
#: their equal shares, in the marginal features.
MARGINAL_SHARES = (0.0, 0.5, 2.0, 4.0)
#: Scale of the worth fractions' log features (and floor of a rank-one denominator).
WORTH_FLOOR = 1e-6
#: Features per sensor token: channel, predictability, then the worths alone and the
#: marginal ones, each as a fraction of tr(M P) and on a signed log scale.
NUM_FEATURES = 2 + 2 * len(SHARES) + 2 * len(MARGINAL_SHARES)
#: Context features: log(1 + tr(M P)).
NUM_CONTEXT = 1
#: Features a prior allocation adds to each token (`with_prior`): K·w_k and
#: log(max(K·w_k, PRIOR_FLOOR)), its share relative to the equal one.
NUM_PRIOR_FEATURES = 2
#: Floor of a prior share in the residual policy's logits, log(max(w_k, PRIOR_FLOOR)): a
#: sensor the prior switches off gets ~1e-4 of the budget, below every rate's onset.
PRIOR_FLOOR = 1e-4
#: How `prior_shares` keys its scheme: "fixed" one key every cycle; "observation" a key
#: folded from the bits of the observed channel (`observation_key`); "scheme" the key the
#: allocator is given each cycle (`episode.scheme_key`, the one mpc gets in an evaluation
#: on the same key: common random numbers), the observation's where none is given.
PRIOR_KEYS = ("fixed", "observation", "scheme")


class SensorTokens(NamedTuple):
    """The token network's input: per-sensor features and the shared context."""

    sensors: Array  # (..., K, NUM_FEATURES)
    context: Array  # (..., NUM_CONTEXT)
    affinity: Array  # (..., K, K) squared prior correlation of the sensors' readings


def covariance_from_observation(cov: Array, num_states: int) -> Array:
    """P (n, n) from the observation's cov group, the inverse of its scaling
    sign(P) log(1 + |P|) on the upper triangle (model §1.11)."""
    upper = jnp.sign(cov) * jnp.expm1(jnp.abs(cov))
    rows, cols = jnp.triu_indices(num_states)
    P = jnp.zeros((num_states, num_states), cov.dtype).at[rows, cols].set(upper)
    return P + jnp.triu(P, 1).T


def channel_from_observation(snr_scaled: Array, scenario: Scenario) -> Array:
    """|h_k|² (K,) from the observation's channel group (the equal-share SNR in dB over
    `env.CHANNEL_DB_SCALE`); a reading at the floor gives the floor's |h|²."""
    s = scenario
    snr_equal = 10.0 ** (snr_scaled * (env.CHANNEL_DB_SCALE / 10.0))
    return snr_equal * s.B_max * s.N0 / (s.p * s.num_sensors)


def _precision(share: float, h2: Array, signal_var: Array, scenario: Scenario) -> Array:
    """π_k (K,) of every sensor at bandwidth share·B_max/K (model §1.3–1.4)."""
    B = jnp.full_like(h2, share) * scenario.B_max / scenario.num_sensors
    return env.rate_precision(B, h2, signal_var, scenario)[1]


def _signed_log(x: Array) -> Array:
    """sign(x) log(1 + |x| / WORTH_FLOOR) / log(1 / WORTH_FLOOR): fractions of tr(M P)
    on a log scale, 0 at 0, ±1 at ±1."""
    return jnp.sign(x) * jnp.log1p(jnp.abs(x) / WORTH_FLOOR) / jnp.log1p(1.0 / WORTH_FLOOR)


def _tokens_one(obs: Observation, scenario: Scenario) -> SensorTokens:
    s = scenario
    P = covariance_from_observation(obs.cov, s.num_states)
    h2 = channel_from_observation(obs.channel, s)
    tiny = jnp.finfo(P.dtype).tiny
    signal_var = env.signal_variance(obs.xhat, P, s)
    trace_MP = jnp.maximum(jnp.sum(s.M * P), tiny)  # tr(M P), M and P symmetric
    pi = {share: _precision(share, h2, signal_var, s) for share in {*SHARES, *MARGINAL_SHARES}}

    def rank_one(P_base: Array, delta_pis: list[Array]) -> Array:
        """(tr(M P_base) − tr(M P')) / tr(M P) (K, len(delta_pis)) of changing each sensor's
        precision alone by each Δπ (K,): P' = P_base − Δπ P_base c cᵀ P_base / (1 + Δπ b),
        with b = cᵀ P_base c and a = cᵀ P_base M P_base c computed once per base."""
        b = jnp.einsum("kn,nm,km->k", s.C, P_base, s.C)
        a = jnp.einsum("kn,nm,km->k", s.C, P_base @ s.M @ P_base, s.C)
        dp = jnp.stack(delta_pis, axis=-1)
        # 1 + Δπ b ≥ 1/(1 + π cᵀP₋ₖc) > 0; floored where rounding could reach 0
        return dp * a[:, None] / jnp.maximum(1.0 + dp * b[:, None], WORTH_FLOOR) / trace_MP

    alone = rank_one(P, [pi[share] for share in SHARES])
    # every sensor at its equal share, then one sensor moved to share·B_max/K
    P_equal = planning.posterior(P, obs.xhat, h2, jnp.full_like(h2, s.B_max / s.num_sensors), s)
    moved = rank_one(P_equal, [pi[share] - pi[1.0] for share in MARGINAL_SHARES])
    predictability = jnp.einsum("kn,nm,km->k", s.C, P, s.C) / jnp.maximum(signal_var, tiny)
    sensors = jnp.concatenate(
        [obs.channel[:, None], predictability[:, None], alone, _signed_log(alone), moved,
         _signed_log(moved)], axis=-1,
    )  # fmt: skip
    return SensorTokens(sensors, jnp.log1p(trace_MP)[None], reading_affinity(P, s.C))


def reading_affinity(P: Array, C: Array) -> Array:
    """ρ_kj = (c_kᵀ P c_j)² / (c_kᵀ P c_k · c_jᵀ P c_j) ∈ [0, 1] (K, K): the squared prior
    correlation of sensors k and j's readings (1 for two sensors of the same state, 0 for
    independent ones; 1 on the diagonal, also for a sensor of a state known exactly)."""
    Y = C @ P @ C.T
    diag = jnp.diagonal(Y)
    scale = diag[:, None] * diag[None, :]
    tiny = jnp.finfo(P.dtype).tiny
    rho = jnp.where(scale > tiny, Y**2 / jnp.where(scale > tiny, scale, 1.0), 0.0)
    return jnp.clip(rho, 0.0, 1.0).at[jnp.diag_indices(C.shape[0])].set(1.0)


def sensor_tokens(obs: Observation, scenario: Scenario) -> SensorTokens:
    """The tokens of the hub's raw observation `obs` (any leading batch axes) in the
    unbatched `scenario` (see the module docstring).

    Args:
      obs: `env.observe`'s observation (not normalised), shape (..., group size).
      scenario: the scenario it was observed in (C, M, the rate and distortion constants).

    Returns:
      `SensorTokens` with sensors (..., K, NUM_FEATURES), context (..., NUM_CONTEXT).
    """
    fn = _tokens_one
    for _ in range(obs.channel.ndim - 1):
        fn = jax.vmap(fn, in_axes=(0, None))
    return fn(obs, scenario)


def hub_state(obs: Observation, scenario: Scenario) -> EnvState:
    """The `EnvState` that the hub's observation determines (one observation, no batch
    axes): x̂, P (`covariance_from_observation`) and |h|² (`channel_from_observation`);
    the true state and the episode counters, which no causal scheme reads, are zero."""
    zero = jnp.zeros((), jnp.int32)
    return EnvState(
        x=jnp.zeros_like(obs.xhat),
        xhat=obs.xhat,
        P=covariance_from_observation(obs.cov, scenario.num_states),
        h2=channel_from_observation(obs.channel, scenario),
        t=zero,
        unstable_count=zero,
        diverged=jnp.zeros((), bool),
    )


def observation_key(obs: Observation) -> Array:
    """A key folded from the bits of one unbatched observation's channel: each cycle's
    fresh Rayleigh draw gives a new key, the same observation the same key."""
    channel = jax.lax.stop_gradient(obs.channel)
    # float64 words bitcast to pairs of uint32: the sum wraps, as a hash may
    words = jax.lax.bitcast_convert_type(channel, jnp.uint32)
    return jax.random.fold_in(jax.random.key(0), jnp.sum(words, dtype=jnp.uint32))


def prior_shares(
    obs: Observation,
    scenario: Scenario,
    scheme: str,
    key_from: str = "fixed",
    key: Array | None = None,
) -> Array:
    """The shares B_k / Σ B_i (..., K) that the registered causal `scheme` allocates at the
    hub's state (`hub_state`), with no gradient: the base of the residual token policy
    (model §6.4). A deterministic scheme such as greedy ignores the key.

    Args:
      obs: `env.observe`'s observation (any leading batch axes).
      scenario: the unbatched scenario it was observed in.
      scheme: a causal registered scheme (e.g. "greedy").
      key_from: `PRIOR_KEYS`: "fixed" plans with key 0 every cycle; "observation" with
        `observation_key`; "scheme" with `key`, the allocator's own key of the cycle
        (`observation_key` where none is given).
      key: with "scheme", the cycle's key (obs's leading batch axes), or None.
    """
    if key_from not in PRIOR_KEYS:
        raise ValueError(f"key_from: must be one of {PRIOR_KEYS}, got {key_from!r}")
    allocate = get_scheme(scheme)

    def one(o: Observation, given: Array | None = None) -> Array:
        if key_from == "fixed":
            planning_key = jax.random.key(0)
        elif key_from == "scheme" and given is not None:
            planning_key = given
        else:
            planning_key = observation_key(o)
        B = allocate(planning_key, hub_state(o, scenario), scenario)
        return planning.bandwidth_shares(B)

    fn = one
    for _ in range(obs.channel.ndim - 1):
        fn = jax.vmap(fn)
    uses_key = key_from == "scheme" and key is not None
    return jax.lax.stop_gradient(fn(obs, key) if uses_key else fn(obs))


def with_prior(tokens: SensorTokens, shares: Array) -> SensorTokens:
    """`tokens` with a prior allocation's shares (..., K) appended to each sensor's
    features (NUM_PRIOR_FEATURES: K·w_k and log(max(K·w_k, PRIOR_FLOOR)))."""
    relative = shares * shares.shape[-1]
    extra = jnp.stack([relative, jnp.log(jnp.maximum(relative, PRIOR_FLOOR))], axis=-1)
    return tokens._replace(sensors=jnp.concatenate([tokens.sensors, extra], axis=-1))


def dummy_tokens(
    dtype: Any = jnp.float32, num_sensors: int = 1, num_features: int = NUM_FEATURES
) -> SensorTokens:
    """Zero tokens of `num_sensors` sensors: the shapes `TokenActor.init` needs
    (`num_features` NUM_FEATURES, + NUM_PRIOR_FEATURES with a prior)."""
    return SensorTokens(
        jnp.zeros((num_sensors, num_features), dtype),
        jnp.zeros((NUM_CONTEXT,), dtype),
        jnp.eye(num_sensors, dtype=dtype),
    )
