"""The networks of every agent (model §4, §6; paper §IV-A, Fig. 3).

Three architectures, picked by `PPOConfig.network`:

- ``"three_path"`` (the paper's, Fig. 3): one Dense(64)+tanh path per
  observation group of `env.Observation` (channel, x̂, P); concatenate;
  Dense(64)+tanh; a residual block y = tanh(x + Dense(64)(tanh(Dense(64)(x))));
  this shared trunk feeds the actor head Dense(64)-tanh-Dense(64)-tanh-Dense(K)
  (the Gaussian mean) and the critic head Dense(64)-tanh-Dense(64)-tanh-Dense(1).
- ``"mlp"`` (the baseline, Stable-Baselines3's default `MlpPolicy`): the groups
  concatenated, then separate actor and critic MLPs, each Dense(64)-tanh-
  Dense(64)-tanh, with the same Dense(K) / Dense(1) output layers.

- ``"tokens"`` (model §6.4, any K): the sensor tokens of `tokens.sensor_tokens` (not the
  observation groups) through `token_features` (deep sets with a pooled context and
  affinity-weighted messages), a per-token Dense(1) actor output (the Gaussian mean of
  each sensor) and a critic Dense(64)-tanh-Dense(1) on the mean and max over tokens; its
  ``log_std`` is one scalar shared by every sensor, so no weight depends on K.

The first two carry a state-independent log-std parameter ``log_std`` (K,) initialised
to 0 (diagonal Gaussian policy), and use SB3's orthogonal initialisation: gain
√2 for every hidden layer (feature extractor included), 0.01 for the policy
head, 1 for the value head, zero biases.

For a scheduling agent (`PPOConfig.action="scheduling"`) the actor head's K outputs
are read as Bernoulli logits (one per sensor: transmit or not) and ``log_std`` is
unused; the networks are the same.

The paper's three-path feature extractor exists once (`three_path_features`): the PPO
network calls it in its own scope (parameter names path_*, merge, residual), the
off-policy actor and critics through the `Trunk` module (trunk/path_*, ...).

Parameters are the Flax variables pytree ``{"params": {...}}`` returned by
`init_params`; `apply` maps (params, observation) to (mean, log_std, value).
Leading batch axes of the observation are kept (mean (..., K), value (...)).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sc3jax.agents.tokens import SensorTokens, dummy_tokens
from sc3jax.loop.env import Observation

Array = jax.Array
Params = Any

NETWORKS = ("three_path", "mlp", "tokens")
HIDDEN = 64
HIDDEN_GAIN = math.sqrt(2.0)
POLICY_GAIN = 0.01
VALUE_GAIN = 1.0


def orthogonal(gain: float) -> Callable[..., Array]:
    """`jax.nn.initializers.orthogonal(gain)` for 2-D kernels, the same matrix up to
    rounding (the Q of the QR decomposition of the same normal draw, R's diagonal made
    positive, is unique), from a Householder QR in plain jnp ops (`_householder_q`).

    Written here because jaxlib 0.10's batched LAPACK QR (`orgqr`, which jax's
    initializer calls) deadlocks on CPU when several run at once inside one vmapped
    program, as the layers of `train_many`'s agents do (seen with 2 seeds on 2 cores).
    """

    def init(key: Array, shape: Sequence[int], dtype: Any = jnp.float32) -> Array:
        if len(shape) != 2:
            raise ValueError(f"orthogonal: a 2-D kernel shape is needed, got {tuple(shape)}")
        rows, cols = shape
        z = jax.random.normal(key, (max(rows, cols), min(rows, cols)), dtype)
        q = _householder_q(z)
        return jnp.asarray(gain, dtype) * (q.T if rows < cols else q)

    return init


@jax.jit  # one compiled program per shape: eager inits (checkpoint templates) reuse it
def _householder_q(z: Array) -> Array:
    """Q (p, q) of z = Q R (p ≥ q) with diag(R) > 0, by q Householder reflections
    H_j = I − 2 v_j v_jᵀ (Golub & Van Loan, Alg. 5.2.1), then Q = H_0 ⋯ H_{q−1} [I; 0]."""
    p, q = z.shape
    rows = jnp.arange(p)

    def reflect(j: Array, carry: tuple[Array, Array]) -> tuple[Array, Array]:
        R, V = carry
        x = jnp.where(rows >= j, R[:, j], 0.0)
        x_j = x[j]
        alpha = -jnp.where(x_j >= 0, 1.0, -1.0) * jnp.linalg.norm(x)  # R_jj, no cancellation
        v = x - alpha * (rows == j)
        v = v / jnp.maximum(jnp.linalg.norm(v), jnp.finfo(z.dtype).tiny)
        return R - 2.0 * jnp.outer(v, v @ R), V.at[:, j].set(v)

    R, V = jax.lax.fori_loop(0, q, reflect, (z, jnp.zeros_like(z)))

    def apply(i: Array, Q: Array) -> Array:
        v = V[:, q - 1 - i]
        return Q - 2.0 * jnp.outer(v, v @ Q)

    Q = jax.lax.fori_loop(0, q, apply, jnp.eye(p, q, dtype=z.dtype))
    return Q * jnp.where(jnp.diagonal(R) >= 0, 1.0, -1.0)[None, :]


def dense(features: int, gain: float, name: str | None = None) -> nn.Dense:
    """Dense layer with orthogonal(gain) kernel and zero bias (SB3 `ortho_init`)."""
    return nn.Dense(
        features,
        kernel_init=orthogonal(gain),
        bias_init=nn.initializers.zeros,
        name=name,
    )


class MLPHead(nn.Module):
    """Dense(h)-tanh-…-Dense(h)-tanh-Dense(out) with SB3 gains."""

    hidden: Sequence[int]
    out: int
    out_gain: float

    @nn.compact
    def __call__(self, x: Array) -> Array:
        for i, h in enumerate(self.hidden):
            x = jnp.tanh(dense(h, HIDDEN_GAIN, name=f"hidden_{i}")(x))
        return dense(self.out, self.out_gain, name="out")(x)


class ResidualBlock(nn.Module):
    """y = tanh(x + Dense(h)(tanh(Dense(h)(x)))) (paper Fig. 3, model §4)."""

    features: int = HIDDEN

    @nn.compact
    def __call__(self, x: Array) -> Array:
        y = jnp.tanh(dense(self.features, HIDDEN_GAIN, name="dense_0")(x))
        return jnp.tanh(x + dense(self.features, HIDDEN_GAIN, name="dense_1")(y))


def three_path_features(obs: Observation, hidden: int) -> Array:
    """The paper's three-path feature extractor (Fig. 3, model §4): per-group Dense(h)+tanh,
    merge Dense(h)+tanh, residual block. Call it inside a compact `__call__`: its layers
    (path_channel, path_xhat, path_cov, merge, residual) belong to the caller's scope."""
    paths = [
        jnp.tanh(dense(hidden, HIDDEN_GAIN, name=f"path_{name}")(x))
        for name, x in zip(Observation._fields, obs, strict=True)
    ]
    x = jnp.tanh(dense(hidden, HIDDEN_GAIN, name="merge")(jnp.concatenate(paths, axis=-1)))
    return ResidualBlock(hidden, name="residual")(x)


class Trunk(nn.Module):
    """`three_path_features` as a module of its own (one per off-policy network)."""

    hidden: int = HIDDEN

    @nn.compact
    def __call__(self, obs: Observation) -> Array:
        return three_path_features(obs, self.hidden)


class ThreePathActorCritic(nn.Module):
    """The paper's three-path feature extractor with shared trunk (model §4)."""

    action_dim: int
    hidden: int = HIDDEN

    @nn.compact
    def __call__(self, obs: Observation) -> tuple[Array, Array, Array]:
        h = self.hidden
        x = three_path_features(obs, h)
        mean = MLPHead((h, h), self.action_dim, POLICY_GAIN, name="actor")(x)
        value = MLPHead((h, h), 1, VALUE_GAIN, name="critic")(x)[..., 0]
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_dim,))
        return mean, log_std, value


class MLPActorCritic(nn.Module):
    """SB3 `MlpPolicy`: concatenated groups, separate 64-64 tanh actor and critic MLPs."""

    action_dim: int
    hidden: int = HIDDEN

    @nn.compact
    def __call__(self, obs: Observation) -> tuple[Array, Array, Array]:
        x = jnp.concatenate(list(obs), axis=-1)
        h = self.hidden
        mean = MLPHead((h, h), self.action_dim, POLICY_GAIN, name="actor")(x)
        value = MLPHead((h, h), 1, VALUE_GAIN, name="critic")(x)[..., 0]
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_dim,))
        return mean, log_std, value


def token_features(tokens: SensorTokens, hidden: int) -> Array:
    """Per-sensor features (..., K, h) of the token network (model §6.4): a shared
    embedding, a pooled context and the peers' affinity-weighted messages. Call it inside
    a compact `__call__`: its layers (embed_0, embed_1, context, output_0) belong to the
    caller's scope."""
    h = hidden
    e = jnp.tanh(dense(h, HIDDEN_GAIN, name="embed_0")(tokens.sensors))
    e = jnp.tanh(dense(h, HIDDEN_GAIN, name="embed_1")(e))  # (..., K, h)
    pooled = jnp.concatenate([jnp.mean(e, axis=-2), jnp.max(e, axis=-2), tokens.context],
                             axis=-1)  # fmt: skip
    context = jnp.tanh(dense(h, HIDDEN_GAIN, name="context")(pooled))  # (..., h)
    rho = tokens.affinity
    # what the sensors that read (nearly) the same thing carry: their affinity-weighted
    # mean, and the affinity-weighted max of e + 1 ∈ (0, 2) (−1: none correlated)
    mean_of_peers = jnp.einsum("...kj,...jh->...kh", rho, e) / jnp.sum(rho, axis=-1,
                                                                        keepdims=True)  # fmt: skip
    max_of_peers = jnp.max(rho[..., :, :, None] ** 4 * (e[..., None, :, :] + 1), axis=-2) - 1
    joined = jnp.concatenate(
        [e, mean_of_peers, max_of_peers, jnp.broadcast_to(context[..., None, :], e.shape)],
        axis=-1,
    )
    return jnp.tanh(dense(h, HIDDEN_GAIN, name="output_0")(joined))


class TokenActor(nn.Module):
    """`token_features` → one score per sensor (Dense(1), gain `out_gain`: at the policy
    gain 0.01 an untrained actor allocates the equal split, at 0 a residual one allocates
    its prior's): APG's token actor (model §6.4)."""

    hidden: int = HIDDEN
    out_gain: float = POLICY_GAIN

    @nn.compact
    def __call__(self, tokens: SensorTokens) -> Array:
        features = token_features(tokens, self.hidden)
        return dense(1, self.out_gain, name="out")(features)[..., 0]


class TokenActorCritic(nn.Module):
    """PPO's token network: `token_features` shared by a per-sensor actor output and a
    critic on their mean and max over sensors; one scalar log-std for every sensor."""

    hidden: int = HIDDEN

    @nn.compact
    def __call__(self, tokens: SensorTokens) -> tuple[Array, Array, Array]:
        z = token_features(tokens, self.hidden)
        mean = dense(1, POLICY_GAIN, name="actor_out")(z)[..., 0]
        pooled = jnp.concatenate([jnp.mean(z, axis=-2), jnp.max(z, axis=-2)], axis=-1)
        value = MLPHead((self.hidden,), 1, VALUE_GAIN, name="critic")(pooled)[..., 0]
        log_std = self.param("log_std", nn.initializers.zeros, ())
        return mean, jnp.broadcast_to(log_std, mean.shape[-1:]), value


def make_network(network: str, action_dim: int, hidden: int = HIDDEN) -> nn.Module:
    """The Flax module for `network` in NETWORKS (`action_dim` is unused by "tokens")."""
    if network == "three_path":
        return ThreePathActorCritic(action_dim, hidden)
    if network == "mlp":
        return MLPActorCritic(action_dim, hidden)
    if network == "tokens":
        return TokenActorCritic(hidden)
    raise ValueError(f"network: must be one of {NETWORKS}, got {network!r}")


def dummy_observation(sizes: Sequence[int], dtype: Any = jnp.float32) -> Observation:
    """A zero observation with group sizes (K, n, n(n+1)/2) (see `env.observation_sizes`)."""
    return Observation(*(jnp.zeros((s,), dtype) for s in sizes))


def init_params(
    key: Array, network: str, sizes: Sequence[int], action_dim: int, hidden: int = HIDDEN
) -> Params:
    """Initial parameters (Flax variables pytree) for observation group sizes `sizes`
    (the token network's do not depend on them)."""
    dummy = dummy_tokens() if network == "tokens" else dummy_observation(sizes)
    return make_network(network, action_dim, hidden).init(key, dummy)


def apply(
    params: Params,
    obs: Observation | SensorTokens,
    network: str,
    action_dim: int,
    hidden: int = HIDDEN,
) -> tuple[Array, Array, Array]:
    """(mean (..., K), log_std (K,), value (...)) of the policy at `obs` (the sensor
    tokens for "tokens")."""
    return make_network(network, action_dim, hidden).apply(params, obs)


def num_params(params: Params) -> int:
    """Number of scalar parameters in a pytree."""
    return sum(int(x.size) for x in jax.tree.leaves(params))
