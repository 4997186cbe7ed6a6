"""Twin delayed DDPG (Fujimoto et al. 2018) in pure JAX, registered as "td3" (model §6).

Defaults are Stable-Baselines3's (SB3 2.x `TD3` constructor): learning_rate 1e-3,
buffer_size 1e6, learning_starts 100, batch_size 256 (SB3 ≥ 2.0; SB3 1.x and the
original paper used 100), tau 0.005, gamma 0.99, train_freq 1, gradient_steps 1,
policy_delay 2, target_policy_noise 0.2, target_noise_clip 0.5. SB3's
`action_noise` default is None (no exploration noise); here it is Gaussian
N(0, 0.1²) per action (`exploration_noise`), the setting of Fujimoto et al. and of
SB3's documented TD3 example. Shared machinery: `agents.offpolicy`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from sc3jax.agents import offpolicy
from sc3jax.agents.core import ConfigChecker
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

PRESETS = offpolicy.PRESETS


@dataclasses.dataclass(frozen=True)
class TD3Config(OffPolicyConfig):
    """TD3 hyperparameters, SB3 defaults (model §6). Frozen and hashable."""

    learning_rate: float = 1e-3
    policy_delay: int = 2
    target_policy_noise: float = 0.2
    target_noise_clip: float = 0.5
    exploration_noise: float = 0.1  # σ of N(0, σ²) added to the actor's action

    def __post_init__(self) -> None:
        super().__post_init__()
        check = ConfigChecker(self)
        check.ints(("policy_delay",), 1)
        check.non_negative(("target_policy_noise", "target_noise_clip", "exploration_noise"))


@struct.dataclass
class TD3Learner:
    """TD3's actor and twin critics, their targets and optimisers."""

    actor_params: Params
    target_actor_params: Params
    critic_params: Params
    target_critic_params: Params
    actor_opt: Any
    critic_opt: Any
    grad_step: Array  # () gradient steps done (the actor trains every policy_delay-th)


def actor_action(params: Params, obs: Observation, config: TD3Config, action_dim: int) -> Array:
    """The deterministic actor tanh(f(o)) in [−1, 1]^K."""
    return jnp.tanh(Actor(action_dim, 1, config.hidden).apply(params, obs))


def init_learner(
    k_actor: Array, k_critic: Array, dummy: Observation, K: int, dtype: Any, config: TD3Config
) -> TD3Learner:
    """Fresh actor and twin critics (targets = copies) and their Adam states."""
    actor_params = Actor(K, 1, config.hidden).init(k_actor, dummy)
    critic_params = TwinQ(config.hidden).init(k_critic, dummy, jnp.zeros((K,), dtype))
    tx = optax.adam(config.learning_rate)
    return TD3Learner(
        actor_params=actor_params,
        target_actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        actor_opt=tx.init(actor_params),
        critic_opt=tx.init(critic_params),
        grad_step=jnp.zeros((), jnp.int32),
    )


def explore(
    learner: TD3Learner, obs: Observation, key: Array, shape: tuple[int, int], dtype: Any,
    config: TD3Config,
) -> Array:  # fmt: skip
    """The actor's action plus N(0, exploration_noise²), clipped to [−1, 1]; (N, K)."""
    action = actor_action(learner.actor_params, obs, config, shape[1])
    noise = config.exploration_noise * jax.random.normal(key, shape, dtype)
    return jnp.clip(action + noise, -1.0, 1.0)


def update(
    learner: TD3Learner, batch: Buffer, key: Array, config: TD3Config
) -> tuple[TD3Learner, dict[str, Array]]:
    """One TD3 gradient step: critics every step; actor and both targets every
    `policy_delay` steps (SB3)."""
    K = batch.action.shape[-1]
    tx = optax.adam(config.learning_rate)
    q = functools.partial(twin_q, config=config)
    noise = config.target_policy_noise * jax.random.normal(key, batch.action.shape)
    noise = jnp.clip(noise, -config.target_noise_clip, config.target_noise_clip)
    next_a = actor_action(learner.target_actor_params, batch.next_obs, config, K)
    next_a = jnp.clip(next_a + noise.astype(next_a.dtype), -1.0, 1.0)
    q_next = jnp.min(q(learner.target_critic_params, batch.next_obs, next_a), axis=0)
    y = jax.lax.stop_gradient(batch.reward + config.gamma * (1.0 - batch.terminated) * q_next)

    def critic_loss(p: Params) -> tuple[Array, Array]:
        values = q(p, batch.obs, batch.action)
        return jnp.sum(jnp.mean((values - y) ** 2, axis=-1)), jnp.mean(values)

    (c_loss, q_mean), g = jax.value_and_grad(critic_loss, has_aux=True)(learner.critic_params)
    upd, critic_opt = tx.update(g, learner.critic_opt, learner.critic_params)
    critic_params = optax.apply_updates(learner.critic_params, upd)
    grad_step = learner.grad_step + 1

    def actor_loss(p: Params) -> Array:
        a = actor_action(p, batch.obs, config, K)
        return -jnp.mean(q(critic_params, batch.obs, a)[0])

    def delayed(_: None) -> tuple:
        a_loss, g = jax.value_and_grad(actor_loss)(learner.actor_params)
        upd, actor_opt = tx.update(g, learner.actor_opt, learner.actor_params)
        actor_params = optax.apply_updates(learner.actor_params, upd)
        return (
            actor_params,
            actor_opt,
            polyak(learner.target_actor_params, actor_params, config.tau),
            polyak(learner.target_critic_params, critic_params, config.tau),
            a_loss,
        )

    def skip(_: None) -> tuple:
        nan = jnp.full((), jnp.nan, c_loss.dtype)
        return (
            learner.actor_params,
            learner.actor_opt,
            learner.target_actor_params,
            learner.target_critic_params,
            nan,
        )

    actor_params, actor_opt, target_actor, target_critic, a_loss = jax.lax.cond(
        grad_step % config.policy_delay == 0, delayed, skip, None
    )
    learner = TD3Learner(
        actor_params=actor_params,
        target_actor_params=target_actor,
        critic_params=critic_params,
        target_critic_params=target_critic,
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        grad_step=grad_step,
    )
    return learner, {"critic_loss": c_loss, "actor_loss": a_loss, "q_mean": q_mean}


def policy_action(params: Params, obs: Observation, config: TD3Config) -> Array:
    """Deterministic action: the actor's output in [−1, 1]^K (model §3.6)."""
    return actor_action(params, obs, config, actor_output_size(params))


TD3 = Algorithm(
    name="td3",
    loss_names=("critic_loss", "actor_loss", "q_mean"),
    init_learner=init_learner,
    explore=explore,
    update=update,
    policy_action=policy_action,
)


#: The shared traceable settings and TD3's noise scales (arithmetic only).
TRACEABLE = (*offpolicy.TRACEABLE, "target_policy_noise", "target_noise_clip",
             "exploration_noise")  # fmt: skip
AGENT = offpolicy.register_algorithm(TD3, TD3Config, PRESETS, TRACEABLE)
#: Pure ``train(key, scenario)`` of a config, and a fresh train state (`agents.offpolicy`).
make_train = AGENT.make_train
init_state = AGENT.init_state
