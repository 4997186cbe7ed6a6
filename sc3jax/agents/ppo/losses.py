"""PPO's advantage estimate, losses and optimiser (model §4; paper eq. L^CLIP)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from sc3jax.agents import networks
from sc3jax.agents.distributions import (
    bernoulli_entropy,
    bernoulli_log_prob,
    gaussian_entropy,
    gaussian_log_prob,
)
from sc3jax.agents.ppo.config import PPOConfig
from sc3jax.loop.env import Observation

Array = jax.Array
Params = Any


def compute_gae(
    rewards: Array,
    values: Array,
    last_value: Array,
    terminated: Array,
    truncated: Array,
    truncation_values: Array,
    gamma: float,
    gae_lambda: float,
) -> tuple[Array, Array]:
    """GAE(γ, λ) over a rollout (time on axis 0) with auto-reset environments.

    values[t] = V(o_t); `last_value` = V(o_T) of the observation after the last
    step; `truncation_values[t]` = V(final_obs_t), used where the episode was
    truncated at step t (bootstrap), ignored where it terminated (no bootstrap):
        δ_t = r_t + γ [(1 − d_t) V(o_{t+1}) + trunc_t V(final_obs_t)] − V(o_t),
        A_t = δ_t + γ λ (1 − d_t) A_{t+1},  d_t = term_t ∨ trunc_t.
    Returns (advantages, returns = advantages + values).
    """
    done = (terminated | truncated).astype(values.dtype)
    boot = gamma * jnp.where(truncated, truncation_values, 0.0)
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    deltas = rewards + boot + gamma * (1.0 - done) * next_values - values

    def body(adv_next: Array, x: tuple[Array, Array]) -> tuple[Array, Array]:
        delta, d = x
        adv = delta + gamma * gae_lambda * (1.0 - d) * adv_next
        return adv, adv

    _, adv = jax.lax.scan(body, jnp.zeros_like(last_value), (deltas, done), reverse=True)
    return adv, adv + values


def normalize_advantages(adv: Array) -> Array:
    """(A − mean A) / (std A + 1e-8) over the minibatch (SB3)."""
    return (adv - adv.mean()) / (adv.std() + 1e-8)


def clipped_surrogate(ratio: Array, adv: Array, clip: float) -> Array:
    """Policy loss −mean(min(r A, clip(r, 1 − ε, 1 + ε) A)) (paper eq. L^CLIP)."""
    return -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip, 1 + clip) * adv))


class Batch(NamedTuple):
    obs: Observation
    action: Array
    log_prob: Array
    advantage: Array
    ret: Array


def ppo_loss(
    params: Params, batch: Batch, config: PPOConfig, action_dim: int
) -> tuple[Array, dict[str, Array]]:
    """L = L^CLIP + vf_coef · mean((V − R)²) − ent_coef · H (model §4); returns (L, pieces)."""
    mean, log_std, value = networks.apply(
        params, batch.obs, config.network, action_dim, config.hidden
    )
    if config.action == "scheduling":  # `mean` is the actor head's K logits
        log_prob = bernoulli_log_prob(batch.action, mean)
        entropy = jnp.mean(bernoulli_entropy(mean))
    else:
        log_prob = gaussian_log_prob(batch.action, mean, log_std)
        entropy = gaussian_entropy(log_std)
    log_ratio = log_prob - batch.log_prob
    ratio = jnp.exp(log_ratio)
    adv = normalize_advantages(batch.advantage) if config.normalize_advantages else batch.advantage
    policy_loss = clipped_surrogate(ratio, adv, config.clip)
    value_loss = jnp.mean((value - batch.ret) ** 2)
    loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * entropy
    aux = {
        "policy_loss": policy_loss,
        "value_loss": value_loss,
        "entropy": entropy,
        "approx_kl": jnp.mean(ratio - 1.0 - log_ratio),  # SB3's estimator
        "clip_fraction": jnp.mean((jnp.abs(ratio - 1.0) > config.clip).astype(ratio.dtype)),
    }
    return loss, aux


def make_optimizer(config: PPOConfig) -> optax.GradientTransformation:
    """optax.chain(clip_by_global_norm, adam(lr, eps)), lr constant unless `anneal_lr`."""
    lr: Any = config.learning_rate
    if config.anneal_lr:
        steps = config.num_updates * config.epochs * config.num_minibatches
        lr = optax.linear_schedule(config.learning_rate, 0.0, steps)
    return optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm), optax.adam(lr, eps=config.adam_eps)
    )
