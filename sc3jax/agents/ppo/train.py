"""Proximal policy optimisation for the bandwidth allocation agent (model §4; paper §III-C,
Table II, Algorithm 1).

    config = PPOConfig()                                   # the paper's settings
    state, metrics = make_train(config)(key, scenario)     # pure; jit / vmap it
    state, metrics = agents.train(key, scenario, config)   # jitted, cached per config
    states, metrics = agents.train_many(keys, scenarios, config)  # vmap, leading axis
    action = policy_action(state.params, obs, config, state.obs_stats)

Everything (rollouts, GAE, all epochs of all updates) runs as one `lax.scan` over
updates inside one `jit`; `train` is a pure function of (key, scenario), so
`jax.vmap` over seeds and over stacked scenarios (`scenario.stack`) works.

Algorithm, following Stable-Baselines3 (SB3) wherever the paper is silent:

- rollouts: `num_envs` auto-resetting environments (`wrappers.vmapped_agent_step`),
  `num_steps` steps each per update; actions a ~ N(μ(o), diag σ²) with a state-independent
  log σ, clipped to [−1, 1] for the environment, the log-prob taken at the
  unclipped sample (as SB3);
- advantages: GAE(γ, λ) (`compute_gae`); at a truncation (episode reached the
  horizon) the value of the pre-reset observation `info["final_obs"]` is
  bootstrapped, at a termination (unstable loop, model §1.10) it is not;
- losses (`ppo_loss`): clipped surrogate (paper eq. L^CLIP) with advantages
  normalised per minibatch, value loss vf_coef · mean((V − R)²) (SB3's form, no ½,
  no value clipping), entropy bonus ent_coef · H;
- optimiser: optax.chain(clip_by_global_norm(max_grad_norm), adam(lr, eps));
  `epochs` passes over the rollout in shuffled minibatches of `minibatch_size`.

Scheduling (`PPOConfig.action="scheduling"`, model §3.7): the actor head's K
outputs are Bernoulli logits ℓ; the sampled 0/1 mask m (sensor k transmits iff m_k = 1)
goes to the environment as B = `wrappers.schedule_to_bandwidth(m, B_max)` (equal split
over the active sensors, B = 0 when none is active) through `env.step_bandwidth`;
log π(m|o) = Σ_k log Bernoulli(m_k; σ(ℓ_k)), entropy Σ_k H(σ(ℓ_k)); the deterministic
action is m = (ℓ > 0). The network's `log_std` is then unused. The default
`action="allocation"` is the Gaussian policy above, unchanged.

Rewards (`PPOConfig.reward`, `sc3jax.loop.reward`, model §1.12): "sampled" is the
environment's r_t = −c_t; "expected" is −(tr(S V) + tr(M P_t)); both multiplied by
`reward_scale`. The defaults (sampled, scale 1,
no normalisation) are the paper's / SB3's; they leave the critic far from the
returns' scale (explained variance ≈ 0) and the actor learns from normalised
Monte-Carlo-like advantages; reward_scale 0.01–0.1, the expected reward and
`normalize_obs` each train a better agent (`experiments/ppo_quality.py`). Optional
observation
normalisation keeps SB3 `VecNormalize`-style running mean/variance per
observation group inside the train state (updated every step, clipped to
±`obs_clip`).

On CPU call `sc3jax.configure_cpu()` before JAX starts (single-threaded Eigen: the
loop's tiny batched matrix products are much faster).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from sc3jax.agents import networks
from sc3jax.agents.core import as_typed_key, masked_mean, report_every, scanned_train
from sc3jax.agents.distributions import bernoulli_log_prob, gaussian_log_prob
from sc3jax.agents.normalization import RunningStats
from sc3jax.agents.ppo.config import PPOConfig
from sc3jax.agents.ppo.losses import Batch, compute_gae, make_optimizer, ppo_loss
from sc3jax.agents.tokens import SensorTokens, sensor_tokens
from sc3jax.loop.env import EnvState, Observation, observation_sizes, reset
from sc3jax.loop.reward import make_training_reward
from sc3jax.loop.scenario import Scenario
from sc3jax.loop.wrappers import vmapped_agent_step

Array = jax.Array
Params = Any


def _maybe_normalize(
    stats: RunningStats | None, obs: Observation, config: PPOConfig
) -> Observation:
    if config.normalize_obs and stats is not None:
        return stats.normalize(obs, config.obs_clip)
    return obs


def _policy_input(
    stats: RunningStats | None, obs: Observation, scenario: Scenario | None, config: PPOConfig
) -> Observation | SensorTokens:
    """What the network reads: the (normalised) observation, or its sensor tokens in
    `scenario` for the token network (model §6.4)."""
    if config.network == "tokens":
        if scenario is None:
            raise ValueError("policy_action: the token network reads the scenario; pass scenario=")
        return sensor_tokens(obs, scenario)
    return _maybe_normalize(stats, obs, config)


@struct.dataclass
class TrainState:
    """Everything `train` carries from one update to the next (all leaves are arrays)."""

    params: Params
    opt_state: Any
    obs_stats: RunningStats
    env_state: EnvState  # (num_envs, ...)
    obs: Observation  # (num_envs, ...) raw current observations
    episode_return: Array  # (num_envs,) running Σ r_t (environment reward −c_t)
    episode_length: Array  # (num_envs,)
    key: Array
    update: Array  # () updates done


class Transition(NamedTuple):
    obs: Observation | SensorTokens  # as the policy saw it (normalised, or its tokens)
    action: Array  # unclipped sample
    log_prob: Array
    value: Array
    reward: Array  # training reward (scaled)
    terminated: Array
    truncated: Array
    final_obs: Observation  # raw pre-reset observation
    cost: Array
    expected_cost: Array  # tr(S V) + tr(M P_t)
    done: Array
    finished_return: Array  # episode return where done, else 0
    finished_length: Array


def _apply(
    params: Params, obs: Observation | SensorTokens, config: PPOConfig
) -> tuple[Array, Array, Array]:
    K = params["params"]["log_std"].shape[-1] if config.network != "tokens" else 0
    return networks.apply(params, obs, config.network, K, config.hidden)


# jitted: op by op, a network's initialisation compiles each of its dozens of ops
@functools.partial(jax.jit, static_argnames=("config",))
def init_state(key: Array, scenario: Scenario, config: PPOConfig) -> TrainState:
    """Fresh network (model §4 init), optimiser, observation stats and `num_envs` reset envs."""
    K, N = scenario.num_sensors, config.num_envs
    sizes = observation_sizes(scenario)
    dtype = scenario.P1.dtype
    key = as_typed_key(key)
    key, k_init, k_reset = jax.random.split(key, 3)
    params = networks.init_params(k_init, config.network, sizes, K, config.hidden)
    env_state, obs = jax.vmap(reset, in_axes=(0, None))(jax.random.split(k_reset, N), scenario)
    return TrainState(
        params=params,
        opt_state=make_optimizer(config).init(params),
        obs_stats=RunningStats.create(sizes, dtype),
        env_state=env_state,
        obs=obs,
        episode_return=jnp.zeros((N,), dtype),
        episode_length=jnp.zeros((N,), jnp.int32),
        key=key,
        update=jnp.zeros((), jnp.int32),
    )


def collect_rollout(
    key: Array, state: TrainState, scenario: Scenario, config: PPOConfig
) -> tuple[TrainState, Transition]:
    """`num_steps` steps of the `num_envs` auto-reset environments under the current policy.

    Returns the state advanced (envs, episode counters, obs stats) and the
    transitions, time-major (num_steps, num_envs, ...). The action noise and the
    environment keys are drawn for the whole rollout up front (fewer ops per step).
    """
    N, steps, K = config.num_envs, config.num_steps, scenario.num_sensors
    dtype = scenario.P1.dtype
    reward_fn = make_training_reward(config.reward, config.reward_scale, scenario)
    scheduling = config.action == "scheduling"
    step_envs = vmapped_agent_step(config.action)
    params = state.params

    def env_step(carry: tuple, x: tuple[Array, Array]) -> tuple[tuple, Transition]:
        stats, env_state, obs, ep_ret, ep_len = carry
        noise, env_keys = x
        if config.normalize_obs:
            stats = stats.update(obs)
        pobs = _policy_input(stats, obs, scenario, config)
        mean, log_std, value = _apply(params, pobs, config)
        if scheduling:  # noise ~ U[0, 1): m_k = 1 with probability σ(ℓ_k)
            action = (noise < jax.nn.sigmoid(mean)).astype(dtype)
            log_prob = bernoulli_log_prob(action, mean)
            env_action = action
        else:
            action = mean + jnp.exp(log_std) * noise
            log_prob = gaussian_log_prob(action, mean, log_std)  # of the unclipped sample
            env_action = jnp.clip(action, -1.0, 1.0)
        env_state, next_obs, reward, done, info = step_envs(
            env_keys, env_state, env_action, scenario
        )
        train_reward, expected = reward_fn(reward, info)
        ep_ret = ep_ret + reward
        ep_len = ep_len + 1
        tr = Transition(
            obs=pobs,
            action=action,
            log_prob=log_prob,
            value=value,
            reward=train_reward,
            terminated=info["terminated"],
            truncated=info["truncated"],
            final_obs=info["final_obs"],
            cost=info["cost"],
            expected_cost=expected,
            done=done,
            finished_return=jnp.where(done, ep_ret, 0.0),
            finished_length=jnp.where(done, ep_len, 0),
        )
        ep_ret = jnp.where(done, 0.0, ep_ret)
        ep_len = jnp.where(done, 0, ep_len)
        return (stats, env_state, next_obs, ep_ret, ep_len), tr

    k_noise, k_env = jax.random.split(key)
    if scheduling:
        noise = jax.random.uniform(k_noise, (steps, N, K), dtype)
    else:
        noise = jax.random.normal(k_noise, (steps, N, K), dtype)
    env_keys = jax.random.split(k_env, steps * N).reshape(steps, N)
    carry = (
        state.obs_stats,
        state.env_state,
        state.obs,
        state.episode_return,
        state.episode_length,
    )
    carry, traj = jax.lax.scan(env_step, carry, (noise, env_keys))
    stats, env_state, obs, ep_ret, ep_len = carry
    state = state.replace(
        obs_stats=stats, env_state=env_state, obs=obs, episode_return=ep_ret, episode_length=ep_len
    )
    return state, traj


def update_step(
    state: TrainState, scenario: Scenario, config: PPOConfig
) -> tuple[TrainState, dict[str, Array]]:
    """One PPO update: rollout, GAE, `epochs` × shuffled minibatches of Adam steps."""
    tx = make_optimizer(config)
    key, k_roll, k_epochs = jax.random.split(state.key, 3)
    params = state.params
    state, traj = collect_rollout(k_roll, state, scenario, config)
    dtype = traj.value.dtype

    # Values for bootstrapping, in one batched pass: the observation after the rollout,
    # and each step's pre-reset observation (used only where the episode was truncated).
    boot_obs = jax.tree.map(lambda f, o: jnp.concatenate([f, o[None]]), traj.final_obs, state.obs)
    _, _, boot = _apply(params, _policy_input(state.obs_stats, boot_obs, scenario, config), config)
    adv, ret = compute_gae(
        traj.reward,
        traj.value,
        boot[-1],
        traj.terminated,
        traj.truncated,
        boot[:-1],
        config.gamma,
        config.gae_lambda,
    )
    flat = jax.tree.map(
        lambda x: x.reshape((config.batch_size,) + x.shape[2:]),
        Batch(traj.obs, traj.action, traj.log_prob, adv, ret),
    )
    K = scenario.num_sensors

    def minibatch_step(carry: tuple, batch: Batch) -> tuple[tuple, dict[str, Array]]:
        params, opt_state = carry
        grads, aux = jax.grad(ppo_loss, has_aux=True)(params, batch, config, K)
        updates, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), aux

    def epoch(carry: tuple, key: Array) -> tuple[tuple, dict[str, Array]]:
        perm = jax.random.permutation(key, config.batch_size)
        shape = (config.num_minibatches, config.minibatch_size)
        shuffled = jax.tree.map(lambda x: x[perm].reshape(shape + x.shape[1:]), flat)
        return jax.lax.scan(minibatch_step, carry, shuffled)

    (params, opt_state), aux = jax.lax.scan(
        epoch, (params, state.opt_state), jax.random.split(k_epochs, config.epochs)
    )
    var_ret = jnp.var(ret)
    metrics = {k: jnp.mean(v) for k, v in aux.items()}
    metrics.update(
        episode_return=masked_mean(traj.finished_return, traj.done),
        episode_length=masked_mean(traj.finished_length.astype(dtype), traj.done),
        episodes=jnp.sum(traj.done),
        cost=jnp.mean(traj.cost),
        expected_cost=jnp.mean(traj.expected_cost),
        explained_variance=jnp.where(
            var_ret > 0, 1.0 - jnp.var(ret - traj.value) / var_ret, jnp.nan
        ),
        env_steps=(state.update + 1) * config.batch_size,
    )
    state = state.replace(params=params, opt_state=opt_state, key=key, update=state.update + 1)
    report_every("ppo", state.update, metrics, config)
    return state, metrics


def make_step(config: PPOConfig) -> Callable[[TrainState, Scenario], tuple[TrainState, dict]]:
    """``step(state, scenario)``: one `update_step`, one metrics record (the agent's step)."""
    return lambda state, scenario: update_step(state, scenario, config)


#: `train(key, scenario) -> (TrainState, metrics)`: all `num_updates` updates as one
#: `lax.scan`; a pure function, to jit and vmap. metrics: dict of (num_updates,) arrays,
#: one entry per update: episode_return (mean Σ −c_t of the episodes that ended in the
#: update, NaN if none), episode_length, episodes, cost (mean c_t over the rollout),
#: expected_cost (mean tr(SV) + tr(M P_t)), policy_loss, value_loss, entropy, approx_kl,
#: clip_fraction (means over all epochs × minibatches), explained_variance (of the
#: rollout values), env_steps (after the update).
make_train = scanned_train(init_state, make_step, lambda config: config.num_updates)


def policy_action(
    params: Params,
    obs: Observation,
    config: PPOConfig,
    obs_stats: RunningStats | None = None,
    scenario: Scenario | None = None,
) -> Array:
    """Deterministic action: the Gaussian mean μ(o) clipped to [−1, 1] (model §3.6 `drl`);
    for `action="scheduling"` the 0/1 mask `logits > 0` (the most likely schedule).

    `obs` may carry leading batch axes. `obs_stats` (the train state's) is required
    when the agent was trained with `normalize_obs`, ignored otherwise; `scenario` (the
    one it allocates in, any K) by the token network.
    """
    if config.normalize_obs and obs_stats is None:
        raise ValueError("policy_action: config.normalize_obs is set, pass the obs_stats")
    mean, _, _ = _apply(params, _policy_input(obs_stats, obs, scenario, config), config)
    if config.action == "scheduling":
        return (mean > 0).astype(mean.dtype)
    return jnp.clip(mean, -1.0, 1.0)
