"""Soft actor-critic (Haarnoja et al. 2018) in pure JAX, registered as "sac" (model §6).

Defaults are Stable-Baselines3's (SB3 2.x `SAC` constructor): learning_rate 3e-4
(actor, critics and entropy coefficient, Adam), buffer_size 1e6, learning_starts
100, batch_size 256, tau 0.005, gamma 0.99, train_freq 1, gradient_steps 1,
ent_coef "auto" (learned, initial value 1.0: SB3's "auto" ≡ "auto_1.0"),
target_entropy "auto" = −K, target update every gradient step, tanh-squashed
diagonal Gaussian with state-dependent log σ clipped to [−20, 2] (SB3 LOG_STD_MIN /
LOG_STD_MAX), twin critics, target = min of the twin target critics − α log π.
The tanh log-det correction uses the exact stable form 2 (log 2 − u − softplus(−2u))
instead of SB3's log(1 − tanh(u)² + 1e-6). Shared machinery: `agents.offpolicy`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from sc3jax.agents import offpolicy
from sc3jax.agents.core import ConfigChecker, is_real
from sc3jax.agents.distributions import squashed_sample
from sc3jax.agents.offpolicy import (
    Actor,
    Algorithm,
    Buffer,
    OffPolicyConfig,
    TwinQ,
    actor_output_size,
    polyak,
    twin_q,
)
from sc3jax.loop.env import Observation

Array = jax.Array
Params = Any

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SB3 sac/policies.py
PRESETS = offpolicy.PRESETS


@dataclasses.dataclass(frozen=True)
class SACConfig(OffPolicyConfig):
    """Soft actor-critic hyperparameters, SB3 defaults (model §6). Frozen and hashable."""

    ent_coef: float | str = "auto"  # "auto" (learned) or a fixed α > 0
    ent_coef_init: float = 1.0  # SB3 "auto" starts at α = 1
    target_entropy: float | str = "auto"  # "auto" = −K

    def __post_init__(self) -> None:
        super().__post_init__()
        check = ConfigChecker(self)
        check.require(
            self.ent_coef == "auto" or (is_real(self.ent_coef) and self.ent_coef > 0),
            "ent_coef",
            'must be "auto" or a finite number > 0',
        )
        check.positive(("ent_coef_init",))
        check.require(
            self.target_entropy == "auto" or is_real(self.target_entropy),
            "target_entropy",
            'must be "auto" or a finite number',
        )


@struct.dataclass
class SACLearner:
    """SAC's networks, target critics, optimisers and entropy coefficient."""

    actor_params: Params
    critic_params: Params
    target_critic_params: Params
    actor_opt: Any
    critic_opt: Any
    log_alpha: Array  # log α (learned or fixed)
    alpha_opt: Any
    grad_step: Array  # () gradient steps done


def actor_distribution(
    params: Params, obs: Observation, config: SACConfig, action_dim: int
) -> tuple[Array, Array]:
    """(mean, log σ clipped to [LOG_STD_MIN, LOG_STD_MAX]) of the pre-tanh Gaussian."""
    out = Actor(action_dim, 2, config.hidden).apply(params, obs)
    mean, log_std = jnp.split(out, 2, axis=-1)
    return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def init_learner(
    k_actor: Array, k_critic: Array, dummy: Observation, K: int, dtype: Any, config: SACConfig
) -> SACLearner:
    """Fresh actor, twin critics (targets = copies), Adam states and log α."""
    actor_params = Actor(K, 2, config.hidden).init(k_actor, dummy)
    critic_params = TwinQ(config.hidden).init(k_critic, dummy, jnp.zeros((K,), dtype))
    tx = optax.adam(config.learning_rate)
    init = config.ent_coef_init if config.ent_coef == "auto" else config.ent_coef
    log_alpha = jnp.asarray(math.log(init), dtype)
    return SACLearner(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        actor_opt=tx.init(actor_params),
        critic_opt=tx.init(critic_params),
        log_alpha=log_alpha,
        alpha_opt=tx.init(log_alpha),
        grad_step=jnp.zeros((), jnp.int32),
    )


def explore(
    learner: SACLearner, obs: Observation, key: Array, shape: tuple[int, int], dtype: Any,
    config: SACConfig,
) -> Array:  # fmt: skip
    """A sample of the squashed Gaussian policy, (N, K)."""
    mean, log_std = actor_distribution(learner.actor_params, obs, config, shape[1])
    action, _ = squashed_sample(mean, log_std, jax.random.normal(key, shape, dtype))
    return action


def _target_entropy(config: SACConfig, K: int) -> float:
    return -float(K) if config.target_entropy == "auto" else float(config.target_entropy)


def update(
    learner: SACLearner, batch: Buffer, key: Array, config: SACConfig
) -> tuple[SACLearner, dict[str, Array]]:
    """One SAC gradient step in SB3's order: entropy coefficient, critics, actor, targets."""
    K = batch.action.shape[-1]
    k_pi, k_next = jax.random.split(key)
    tx = optax.adam(config.learning_rate)
    q = functools.partial(twin_q, config=config)
    # entropy coefficient (SB3: loss −log α · (log π + target entropy), log π detached)
    mean, log_std = actor_distribution(learner.actor_params, batch.obs, config, K)
    _, log_pi = squashed_sample(mean, log_std, jax.random.normal(k_pi, mean.shape, mean.dtype))
    log_alpha, alpha_opt = learner.log_alpha, learner.alpha_opt
    if config.ent_coef == "auto":
        err = jax.lax.stop_gradient(log_pi + _target_entropy(config, K))
        g = jax.grad(lambda la: -jnp.mean(la * err))(log_alpha)
        upd, alpha_opt = tx.update(g, alpha_opt, log_alpha)
        log_alpha = optax.apply_updates(log_alpha, upd)
    alpha = jnp.exp(learner.log_alpha)  # SB3 uses the coefficient from before this step
    # critics
    n_mean, n_log_std = actor_distribution(learner.actor_params, batch.next_obs, config, K)
    noise = jax.random.normal(k_next, n_mean.shape, n_mean.dtype)
    next_a, next_logp = squashed_sample(n_mean, n_log_std, noise)
    q_next = jnp.min(q(learner.target_critic_params, batch.next_obs, next_a), axis=0)
    y = batch.reward + config.gamma * (1.0 - batch.terminated) * (q_next - alpha * next_logp)
    y = jax.lax.stop_gradient(y)

    def critic_loss(p: Params) -> tuple[Array, Array]:
        values = q(p, batch.obs, batch.action)
        return 0.5 * jnp.sum(jnp.mean((values - y) ** 2, axis=-1)), jnp.mean(values)

    (c_loss, q_mean), g = jax.value_and_grad(critic_loss, has_aux=True)(learner.critic_params)
    upd, critic_opt = tx.update(g, learner.critic_opt, learner.critic_params)
    critic_params = optax.apply_updates(learner.critic_params, upd)

    # actor (against the updated critics, as SB3)
    eps = jax.random.normal(k_pi, mean.shape, mean.dtype)

    def actor_loss(p: Params) -> tuple[Array, Array]:
        m, ls = actor_distribution(p, batch.obs, config, K)
        a, logp = squashed_sample(m, ls, eps)
        q_min = jnp.min(q(critic_params, batch.obs, a), axis=0)
        return jnp.mean(alpha * logp - q_min), -jnp.mean(logp)

    (a_loss, entropy), g = jax.value_and_grad(actor_loss, has_aux=True)(learner.actor_params)
    upd, actor_opt = tx.update(g, learner.actor_opt, learner.actor_params)
    actor_params = optax.apply_updates(learner.actor_params, upd)
    learner = SACLearner(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=polyak(learner.target_critic_params, critic_params, config.tau),
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        log_alpha=log_alpha,
        alpha_opt=alpha_opt,
        grad_step=learner.grad_step + 1,
    )
    metrics = {"critic_loss": c_loss, "actor_loss": a_loss, "q_mean": q_mean,
               "entropy": entropy, "ent_coef": alpha}  # fmt: skip
    return learner, metrics


def policy_action(params: Params, obs: Observation, config: SACConfig) -> Array:
    """Deterministic action tanh(μ(o)) in [−1, 1]^K (model §3.6)."""
    mean, _ = actor_distribution(params, obs, config, actor_output_size(params) // 2)
    return jnp.tanh(mean)


SAC = Algorithm(
    name="sac",
    loss_names=("critic_loss", "actor_loss", "q_mean", "entropy", "ent_coef"),
    init_learner=init_learner,
    explore=explore,
    update=update,
    policy_action=policy_action,
)


AGENT = offpolicy.register_algorithm(SAC, SACConfig, PRESETS)
#: Pure ``train(key, scenario)`` of a config, and a fresh train state (`agents.offpolicy`).
make_train = AGENT.make_train
init_state = AGENT.init_state
