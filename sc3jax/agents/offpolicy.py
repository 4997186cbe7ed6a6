"""The shared machinery of the off-policy agents (SAC, TD3; model §6): config fields,
the replay buffer on the device, the environment/store/train step and the trainer.

    config = SACConfig(total_steps=100_000)                 # or TD3Config(...)
    state, metrics = agents.train(key, scenario, config)    # jitted, cached per config
    states, metrics = agents.train_many(keys, scenarios, config)

An algorithm (`sac.SAC`, `td3.TD3`) is an `Algorithm`: how it initialises its
learner (networks, targets, optimisers), explores, takes one gradient step and acts.
Everything else is here, once. Everything (environment steps, replay-buffer writes
and reads, every gradient step) runs as one `lax.scan` over logging cycles of
`log_every` environment steps (an inner `lax.scan` over the cycle's steps) inside one
`jit`. The replay buffer is a set of fixed-size device arrays in the train state
(capacity min(buffer_size, total_steps) transitions, a ring), so `train` is a pure
function of (key, scenario) and `jax.vmap` over seeds and stacked scenarios works.

Shared rules (Stable-Baselines3): uniformly random actions in [−1, 1]^K while fewer
than `learning_starts` transitions were collected; training starts once more than
`learning_starts` were; critic targets bootstrap from the pre-reset observation
`info["final_obs"]` at a truncation (time limit) and not at a termination (unstable
loop, model §1.10), as SB3's `handle_timeout_termination`. With `num_envs` N > 1, each
vector step adds N transitions and (every `train_freq` vector steps) does
`gradient_steps` gradient steps, as SB3 with a VecEnv. Rewards (`reward`,
`reward_scale`) as every agent's (`sc3jax.loop.reward`, model §1.12).

Networks: the paper's three-path trunk (`networks.Trunk`), one independent trunk per
network (actor, each critic), then Dense(64)-tanh-Dense(64)-tanh heads (the critic's
head takes [trunk features, action]) — SB3's SAC/TD3 default is a 256-256 ReLU MLP.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from sc3jax.agents.core import ConfigChecker, as_typed_key, masked_mean, scanned_train
from sc3jax.agents.networks import (
    HIDDEN,
    POLICY_GAIN,
    VALUE_GAIN,
    MLPHead,
    Trunk,
    dummy_observation,
)
from sc3jax.agents.registry import AgentSpec, register_agent
from sc3jax.loop.env import EnvState, Observation, observation_sizes, reset
from sc3jax.loop.reward import REWARDS, make_training_reward
from sc3jax.loop.scenario import Scenario
from sc3jax.loop.wrappers import vmapped_agent_step

Array = jax.Array
Params = Any


# --------------------------------------------------------------------------- config

#: Named options of both algorithms: "sb3" is SB3's defaults; "tuned" adds PPO's tuned
#: reward and scale (model §1.12).
PRESETS: dict[str, dict[str, Any]] = {
    "sb3": {},
    "tuned": {"reward": "expected", "reward_scale": 0.1},
}


#: The float settings of both off-policy agents that `train_many` may trace (used only in
#: arithmetic: Adam's step size, Polyak's rate, the discount, the reward scale).
TRACEABLE = ("learning_rate", "tau", "gamma", "reward_scale")


@dataclasses.dataclass(frozen=True)
class OffPolicyConfig:
    """Fields shared by SAC and TD3 (SB3 defaults; model §6)."""

    total_steps: int = 100_000
    learning_rate: float = 3e-4
    buffer_size: int = 1_000_000  # capped to total_steps (`capacity`)
    learning_starts: int = 100
    batch_size: int = 256
    tau: float = 0.005
    gamma: float = 0.99
    train_freq: int = 1  # vector steps between training calls
    gradient_steps: int = 1  # gradient steps per training call
    num_envs: int = 1
    hidden: int = HIDDEN
    reward: str = "sampled"  # sc3jax.loop.reward.REWARDS
    reward_scale: float = 1.0
    log_every: int = 1000  # env steps (transitions) per metrics record

    def __post_init__(self) -> None:
        check = ConfigChecker(self)
        check.ints(("total_steps", "buffer_size", "batch_size", "train_freq", "gradient_steps",
                    "num_envs", "hidden", "log_every"), 1)  # fmt: skip
        check.ints(("learning_starts",), 0)
        check.positive(("learning_rate", "reward_scale"))
        check.interval("tau", 0.0, 1.0, closed_low=False)
        check.interval("gamma", 0.0, 1.0, closed_low=False)
        check.choice("reward", REWARDS)
        check.require(
            self.log_every % self.num_envs == 0,
            "log_every",
            f"must be a multiple of num_envs = {self.num_envs}",
        )
        check.require(
            self.total_steps >= self.log_every,
            "total_steps",
            f"must be >= log_every = {self.log_every}",
        )

    @property
    def capacity(self) -> int:
        """Replay-buffer size: min(buffer_size, total_steps), at least num_envs."""
        return max(min(self.buffer_size, self.total_steps), self.num_envs)

    @property
    def num_cycles(self) -> int:
        """Metrics records: total_steps // log_every (the remainder is not run)."""
        return self.total_steps // self.log_every

    @property
    def steps_per_cycle(self) -> int:
        """Vector steps per logging cycle, log_every // num_envs."""
        return self.log_every // self.num_envs


# --------------------------------------------------------------------------- networks


class Actor(nn.Module):
    """Trunk → Dense(h)-tanh-Dense(h)-tanh-Dense(outputs·K) (policy gain 0.01)."""

    action_dim: int
    outputs: int  # values per action dimension (SAC: mean and log σ; TD3: the action)
    hidden: int = HIDDEN

    @nn.compact
    def __call__(self, obs: Observation) -> Array:
        x = Trunk(self.hidden, name="trunk")(obs)
        h = self.hidden
        return MLPHead((h, h), self.outputs * self.action_dim, POLICY_GAIN, name="head")(x)


class QNetwork(nn.Module):
    """Trunk(obs) ++ action → Dense(h)-tanh-Dense(h)-tanh-Dense(1)."""

    hidden: int = HIDDEN

    @nn.compact
    def __call__(self, obs: Observation, action: Array) -> Array:
        x = Trunk(self.hidden, name="trunk")(obs)
        x = jnp.concatenate([x, action], axis=-1)
        h = self.hidden
        return MLPHead((h, h), 1, VALUE_GAIN, name="head")(x)[..., 0]


class TwinQ(nn.Module):
    """Two independent Q networks; returns (2, ...)."""

    hidden: int = HIDDEN

    @nn.compact
    def __call__(self, obs: Observation, action: Array) -> Array:
        q1 = QNetwork(self.hidden, name="q1")(obs, action)
        q2 = QNetwork(self.hidden, name="q2")(obs, action)
        return jnp.stack([q1, q2])


def twin_q(params: Params, obs: Observation, action: Array, config: OffPolicyConfig) -> Array:
    """Both critics' values (2, ...)."""
    return TwinQ(config.hidden).apply(params, obs, action)


def polyak(target: Params, online: Params, tau: float) -> Params:
    """target ← (1 − τ) target + τ online."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def actor_output_size(actor_params: Params) -> int:
    """Width of the actor's output layer."""
    return actor_params["params"]["head"]["out"]["bias"].shape[-1]


# --------------------------------------------------------------------------- algorithm


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """One off-policy algorithm, as the shared trainer calls it.

    Attributes:
      name: "sac" or "td3".
      loss_names: the per-gradient-step metrics `update` returns.
      init_learner: (actor key, critic key, dummy obs, K, dtype, config) -> learner.
      explore: (learner, obs (N, ...), key, (N, K), dtype, config) -> actions (N, K).
      update: (learner, batch, key, config) -> (learner, metrics).
      policy_action: (actor params, obs, config) -> deterministic action in [−1, 1]^K.
    """

    name: str
    loss_names: tuple[str, ...]
    init_learner: Callable[..., Any]
    explore: Callable[..., Array]
    update: Callable[..., tuple[Any, dict[str, Array]]]
    policy_action: Callable[[Params, Observation, Any], Array]


# --------------------------------------------------------------------------- state


@struct.dataclass
class Buffer:
    """Replay ring buffer of `capacity` transitions (all device arrays)."""

    obs: Observation
    action: Array
    reward: Array  # training reward (scaled)
    next_obs: Observation  # pre-reset observation after the step
    terminated: Array  # no bootstrap where True
    ptr: Array  # () next write index
    size: Array  # () filled entries


@struct.dataclass
class OffPolicyState:
    """Everything the off-policy trainer carries: the algorithm's learner, the buffer and
    the environments."""

    learner: Any  # sac.SACLearner or td3.TD3Learner
    buffer: Buffer
    env_state: EnvState  # (num_envs, ...)
    obs: Observation  # (num_envs, ...)
    episode_return: Array  # (num_envs,) running Σ −c_t
    episode_length: Array
    key: Array
    step: Array  # () vector steps done

    @property
    def params(self) -> Params:
        """The actor's parameters."""
        return self.learner.actor_params


# jitted: op by op, a network's initialisation compiles each of its dozens of ops
@functools.partial(jax.jit, static_argnames=("config", "algorithm"))
def init_state(
    key: Array, scenario: Scenario, config: OffPolicyConfig, algorithm: Algorithm
) -> OffPolicyState:
    """Fresh learner, an empty buffer and `num_envs` reset environments."""
    K, N, capacity = scenario.num_sensors, config.num_envs, config.capacity
    sizes = observation_sizes(scenario)
    dtype = scenario.P1.dtype
    key = as_typed_key(key)
    key, k_actor, k_critic, k_reset = jax.random.split(key, 4)
    dummy = dummy_observation(sizes, dtype)
    learner = algorithm.init_learner(k_actor, k_critic, dummy, K, dtype, config)
    env_state, obs = jax.vmap(reset, in_axes=(0, None))(jax.random.split(k_reset, N), scenario)
    empty = Observation(*(jnp.zeros((capacity, s), dtype) for s in sizes))
    buffer = Buffer(
        obs=empty,
        action=jnp.zeros((capacity, K), dtype),
        reward=jnp.zeros((capacity,), dtype),
        next_obs=empty,
        terminated=jnp.zeros((capacity,), bool),
        ptr=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )
    return OffPolicyState(
        learner=learner,
        buffer=buffer,
        env_state=env_state,
        obs=obs,
        episode_return=jnp.zeros((N,), dtype),
        episode_length=jnp.zeros((N,), jnp.int32),
        key=key,
        step=jnp.zeros((), jnp.int32),
    )


# --------------------------------------------------------------------------- trainer


def _store(buffer: Buffer, obs: Observation, action: Array, reward: Array, info: dict,
           capacity: int) -> Buffer:  # fmt: skip
    """Write one vector step's N transitions at the ring pointer."""
    N = action.shape[0]
    idx = (buffer.ptr + jnp.arange(N)) % capacity
    put = lambda buf, x: buf.at[idx].set(x)  # noqa: E731
    return Buffer(
        obs=jax.tree.map(put, buffer.obs, obs),
        action=put(buffer.action, action),
        reward=put(buffer.reward, reward),
        next_obs=jax.tree.map(put, buffer.next_obs, info["final_obs"]),
        terminated=put(buffer.terminated, info["terminated"]),
        ptr=(buffer.ptr + N) % capacity,
        size=jnp.minimum(buffer.size + N, capacity),
    )


def _sample(buffer: Buffer, key: Array, batch_size: int, dtype: Any) -> Buffer:
    """A uniform minibatch of stored transitions (terminated as a float mask)."""
    i = jax.random.randint(key, (batch_size,), 0, buffer.size)
    return Buffer(
        obs=jax.tree.map(lambda x: x[i], buffer.obs),
        action=buffer.action[i],
        reward=buffer.reward[i],
        next_obs=jax.tree.map(lambda x: x[i], buffer.next_obs),
        terminated=buffer.terminated[i].astype(dtype),
        ptr=buffer.ptr,
        size=buffer.size,
    )


def env_step(
    state: OffPolicyState, scenario: Scenario, config: OffPolicyConfig, algorithm: Algorithm
) -> tuple[OffPolicyState, dict[str, Array]]:
    """One vector step: act, step the environments, store, maybe train."""
    N, K = config.num_envs, scenario.num_sensors
    dtype = scenario.P1.dtype
    key, k_act, k_rand, k_env, k_train = jax.random.split(state.key, 5)
    action = algorithm.explore(state.learner, state.obs, k_act, (N, K), dtype, config)
    random_action = jax.random.uniform(k_rand, (N, K), dtype, -1.0, 1.0)
    warmup = state.step * N < config.learning_starts
    action = jnp.where(warmup, random_action, action)
    step_envs = vmapped_agent_step("allocation")
    env_state, next_obs, reward, done, info = step_envs(
        jax.random.split(k_env, N), state.env_state, action, scenario
    )
    reward_fn = make_training_reward(config.reward, config.reward_scale, scenario)
    train_reward, expected = reward_fn(reward, info)
    ep_ret = state.episode_return + reward
    ep_len = state.episode_length + 1
    buffer = _store(state.buffer, state.obs, action, train_reward.astype(dtype), info,
                    config.capacity)  # fmt: skip
    step = state.step + 1
    state = state.replace(
        buffer=buffer,
        env_state=env_state,
        obs=next_obs,
        episode_return=jnp.where(done, 0.0, ep_ret),
        episode_length=jnp.where(done, 0, ep_len),
        key=key,
        step=step,
    )
    names = algorithm.loss_names

    def train_call(state: OffPolicyState) -> tuple[OffPolicyState, dict[str, Array]]:
        def grad_step(learner: Any, k: Array) -> tuple[Any, dict[str, Array]]:
            k_idx, k_upd = jax.random.split(k)
            batch = _sample(state.buffer, k_idx, config.batch_size, dtype)
            return algorithm.update(learner, batch, k_upd, config)

        keys = jax.random.split(k_train, config.gradient_steps)
        learner, m = jax.lax.scan(grad_step, state.learner, keys)
        return state.replace(learner=learner), {k: jnp.nanmean(m[k]) for k in names}

    def no_train(state: OffPolicyState) -> tuple[OffPolicyState, dict[str, Array]]:
        return state, {k: jnp.full((), jnp.nan, dtype) for k in names}

    ready = (step * N > config.learning_starts) & (step % config.train_freq == 0)
    state, losses = jax.lax.cond(ready, train_call, no_train, state)
    out = {
        "cost": jnp.mean(info["cost"]),
        "expected_cost": jnp.mean(expected),
        "done": done,
        "finished_return": jnp.where(done, ep_ret, 0.0),
        "finished_length": jnp.where(done, ep_len, 0).astype(dtype),
        **losses,
    }
    return state, out


def make_step(
    config: OffPolicyConfig, algorithm: Algorithm
) -> Callable[[OffPolicyState, Scenario], tuple[OffPolicyState, dict]]:
    """``step(state, scenario)``: one logging cycle of `log_every` env steps, one metrics
    record: cost (mean c_t over the cycle's training steps), expected_cost (mean tr(SV) +
    tr(M P_t)), episode_return (mean Σ −c_t of the episodes that ended in the cycle,
    NaN if none), episode_length, episodes, the mean losses of the cycle's gradient
    steps (`algorithm.loss_names`; NaN before training starts), env_steps (after the
    cycle). `train` (`core.scanned_train`) runs `num_cycles` of them in one scan.
    """

    def cycle(state: OffPolicyState, scenario: Scenario) -> tuple[OffPolicyState, dict]:
        state, per = jax.lax.scan(
            lambda s, _: env_step(s, scenario, config, algorithm),
            state,
            None,
            length=config.steps_per_cycle,
        )
        dtype = per["cost"].dtype
        metrics = {k: masked_mean(per[k], jnp.ones_like(per[k], bool))
                   for k in algorithm.loss_names}  # fmt: skip
        metrics.update(
            cost=jnp.mean(per["cost"]),
            expected_cost=jnp.mean(per["expected_cost"]),
            episode_return=masked_mean(per["finished_return"], per["done"]),
            episode_length=masked_mean(per["finished_length"], per["done"]),
            episodes=jnp.sum(per["done"]),
            env_steps=(state.step * config.num_envs).astype(jnp.int32),
        )
        metrics["cost"] = metrics["cost"].astype(dtype)
        return state, metrics

    return cycle


def register_algorithm(
    algorithm: Algorithm,
    config_type: type,
    presets: dict[str, dict[str, Any]],
    traceable: tuple[str, ...] = TRACEABLE,
) -> AgentSpec:
    """Register an off-policy algorithm as an agent: its trainer and train-state template
    are this module's, its deterministic actor the algorithm's; `traceable` its float
    settings that `train_many` may trace."""
    init = functools.partial(init_state, algorithm=algorithm)
    step = functools.partial(make_step, algorithm=algorithm)
    return register_agent(
        AgentSpec(
            name=algorithm.name,
            config_type=config_type,
            presets=presets,
            make_train=scanned_train(init, step, lambda config: config.num_cycles),
            init_state=init,
            make_step=step,
            num_records=lambda config: config.num_cycles,
            policy_params=lambda state: state.learner.actor_params,
            policy_action=algorithm.policy_action,
            default_preset="tuned",
            traceable=traceable,
        )
    )
