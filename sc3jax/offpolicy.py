"""Off-policy actor-critic trainers for the bandwidth allocation agent: SAC and TD3 in
pure JAX, in the style of `sc3jax.ppo` (SPEC §4 baselines of the DRL agent).

    config = SACConfig(total_steps=100_000)                 # or TD3Config(...)
    state, metrics = make_train(config)(key, scenario)      # pure; jit / vmap it
    state, metrics = train(key, scenario, config)           # jitted, cached per config
    states, metrics = train_many(keys, scenarios, config)   # vmap over a leading axis
    scheme = agent_scheme(state, config)                    # (key, env state, scenario) -> B
    result = evaluate_offpolicy(scenario, state, config, key, episodes)  # EvalResult

Everything (environment steps, replay-buffer writes and reads, every gradient step)
runs as one `lax.scan` over logging cycles of `log_every` environment steps (an inner
`lax.scan` over the cycle's steps) inside one `jit`. The replay buffer is a set of
fixed-size device arrays in the train state (capacity min(buffer_size, total_steps)
transitions, a ring), so `train` is a pure function of (key, scenario) and `jax.vmap`
over seeds and stacked scenarios works.

Defaults are Stable-Baselines3's (SB3 2.x, `stable_baselines3/sac/sac.py` and
`stable_baselines3/td3/td3.py` constructor defaults, and their docs pages
https://stable-baselines3.readthedocs.io/en/master/modules/sac.html and .../td3.html):

- SAC: learning_rate 3e-4 (actor, critics and entropy coefficient, Adam), buffer_size
  1e6, learning_starts 100, batch_size 256, tau 0.005, gamma 0.99, train_freq 1,
  gradient_steps 1, ent_coef "auto" (learned, initial value 1.0, SB3's "auto" ≡
  "auto_1.0"), target_entropy "auto" = −K (−dim of the action space), target update
  every gradient step (target_update_interval 1), tanh-squashed diagonal Gaussian with
  state-dependent log σ clipped to [−20, 2] (SB3 LOG_STD_MIN / LOG_STD_MAX), twin
  critics, target = min of the twin target critics − α log π.
- TD3: learning_rate 1e-3, buffer_size 1e6, learning_starts 100, batch_size 256 (SB3 ≥
  2.0 — SB3 1.x and the original TD3 paper used 100), tau 0.005, gamma 0.99, train_freq
  1, gradient_steps 1, policy_delay 2, target_policy_noise 0.2, target_noise_clip 0.5.
  SB3's `action_noise` default is None (no exploration noise); we use Gaussian
  N(0, 0.1²) per action (`exploration_noise` 0.1), the setting of Fujimoto et al. (2018)
  and of SB3's documented TD3 example (`NormalActionNoise(sigma=0.1)`).
- Both (SB3): uniformly random actions in [−1, 1]^K while fewer than `learning_starts`
  transitions were collected; training starts once more than `learning_starts` were;
  critic targets bootstrap from the pre-reset observation `info["final_obs"]` at a
  truncation (time limit) and not at a termination (unstable loop, SPEC §1), as SB3's
  `handle_timeout_termination`.

Differences from SB3 (deliberate): the networks are the paper's three-path trunk of
`sc3jax.networks` (per-group Dense(64)+tanh paths, merge, residual block; orthogonal
init), one independent trunk per network (actor, each critic), then Dense(64)-tanh-
Dense(64)-tanh heads (the critic's head takes [trunk features, action]) — SB3's SAC/TD3
default is a 256-256 ReLU MLP; the tanh log-det correction uses the exact stable form
2 (log 2 − u − softplus(−2u)) instead of SB3's log(1 − tanh(u)² + 1e-6).

Rewards (`reward`, `reward_scale`) as in PPO: "sampled" r_t = −c_t, "expected"
−(tr(S V) + tr(M P_t)); both times `reward_scale`. `reward="expected", reward_scale=0.1`
(`PRESETS["tuned"]`) is the sensible option (it is PPO's tuned preset's reward).

With `num_envs` N > 1, each vector step adds N transitions and (every `train_freq`
vector steps) does `gradient_steps` gradient steps, as SB3 with a VecEnv.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from sc3jax import allocation, env, networks
from sc3jax.env import EnvState, Observation
from sc3jax.evaluate import EvalResult, _check_episodes, _result, episode_metrics, summarize
from sc3jax.networks import HIDDEN, HIDDEN_GAIN, POLICY_GAIN, VALUE_GAIN, ResidualBlock, _dense
from sc3jax.ppo import REWARDS, as_typed_key, gaussian_log_prob
from sc3jax.scenario import Scenario

Array = jax.Array
Params = Any

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SB3 sac/policies.py
#: Named options shared by both algorithms (the reward PPO's "tuned" preset uses).
PRESETS: dict[str, dict[str, Any]] = {
    "sb3": {},
    "tuned": {"reward": "expected", "reward_scale": 0.1},
}


# --------------------------------------------------------------------------- configs


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclasses.dataclass(frozen=True)
class _OffPolicyConfig:
    """Fields shared by SAC and TD3 (see the module docstring for their sources)."""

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
    reward: str = "sampled"  # ppo.REWARDS
    reward_scale: float = 1.0
    log_every: int = 1000  # env steps (transitions) per metrics record

    def _check(self, ok: bool, name: str, rule: str) -> None:
        if not ok:
            raise ValueError(f"{type(self).__name__}.{name}: {rule}, got {getattr(self, name)!r}")

    def __post_init__(self) -> None:
        check = self._check
        for name in (
            "total_steps",
            "buffer_size",
            "batch_size",
            "train_freq",
            "gradient_steps",
            "num_envs",
            "hidden",
            "log_every",
        ):
            v = getattr(self, name)
            check(_is_int(v) and v >= 1, name, "must be an int >= 1")
        check(
            _is_int(self.learning_starts) and self.learning_starts >= 0,
            "learning_starts",
            "must be an int >= 0",
        )
        for name in ("learning_rate", "reward_scale"):
            v = getattr(self, name)
            check(_is_real(v) and v > 0, name, "must be a finite number > 0")
        check(_is_real(self.tau) and 0 < self.tau <= 1, "tau", "must lie in (0, 1]")
        check(_is_real(self.gamma) and 0 < self.gamma <= 1, "gamma", "must lie in (0, 1]")
        check(self.reward in REWARDS, "reward", f"must be one of {REWARDS}")
        check(
            self.log_every % self.num_envs == 0,
            "log_every",
            f"must be a multiple of num_envs = {self.num_envs}",
        )
        check(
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


@dataclasses.dataclass(frozen=True)
class SACConfig(_OffPolicyConfig):
    """Soft actor-critic (Haarnoja et al. 2018), SB3 defaults. Frozen and hashable."""

    ent_coef: float | str = "auto"  # "auto" (learned) or a fixed α > 0
    ent_coef_init: float = 1.0  # SB3 "auto" starts at α = 1
    target_entropy: float | str = "auto"  # "auto" = −K

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check(
            self.ent_coef == "auto" or (_is_real(self.ent_coef) and self.ent_coef > 0),
            "ent_coef",
            'must be "auto" or a finite number > 0',
        )
        self._check(
            _is_real(self.ent_coef_init) and self.ent_coef_init > 0,
            "ent_coef_init",
            "must be a finite number > 0",
        )
        self._check(
            self.target_entropy == "auto" or _is_real(self.target_entropy),
            "target_entropy",
            'must be "auto" or a finite number',
        )


@dataclasses.dataclass(frozen=True)
class TD3Config(_OffPolicyConfig):
    """Twin delayed DDPG (Fujimoto et al. 2018), SB3 defaults. Frozen and hashable."""

    learning_rate: float = 1e-3
    policy_delay: int = 2
    target_policy_noise: float = 0.2
    target_noise_clip: float = 0.5
    exploration_noise: float = 0.1  # σ of N(0, σ²) added to the actor's action

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check(
            _is_int(self.policy_delay) and self.policy_delay >= 1,
            "policy_delay",
            "must be an int >= 1",
        )
        for name in ("target_policy_noise", "target_noise_clip", "exploration_noise"):
            v = getattr(self, name)
            self._check(_is_real(v) and v >= 0, name, "must be a finite number >= 0")


Config = SACConfig | TD3Config


# --------------------------------------------------------------------------- networks


class Trunk(nn.Module):
    """The paper's three-path feature extractor (`networks.ThreePathActorCritic` minus its
    heads): per-group Dense(h)+tanh, merge Dense(h)+tanh, residual block."""

    hidden: int = HIDDEN

    @nn.compact
    def __call__(self, obs: Observation) -> Array:
        h = self.hidden
        paths = [
            jnp.tanh(_dense(h, HIDDEN_GAIN, name=f"path_{name}")(x))
            for name, x in zip(Observation._fields, obs, strict=True)
        ]
        x = jnp.tanh(_dense(h, HIDDEN_GAIN, name="merge")(jnp.concatenate(paths, axis=-1)))
        return ResidualBlock(h, name="residual")(x)


class Actor(nn.Module):
    """Trunk → Dense(h)-tanh-Dense(h)-tanh-Dense(outputs·K) (policy gain 0.01)."""

    action_dim: int
    outputs: int  # 2 for SAC (mean, log σ), 1 for TD3
    hidden: int = HIDDEN

    @nn.compact
    def __call__(self, obs: Observation) -> Array:
        x = Trunk(self.hidden, name="trunk")(obs)
        h = self.hidden
        return networks._Head((h, h), self.outputs * self.action_dim, POLICY_GAIN, name="head")(x)


class QNetwork(nn.Module):
    """Trunk(obs) ++ action → Dense(h)-tanh-Dense(h)-tanh-Dense(1)."""

    hidden: int = HIDDEN

    @nn.compact
    def __call__(self, obs: Observation, action: Array) -> Array:
        x = Trunk(self.hidden, name="trunk")(obs)
        x = jnp.concatenate([x, action], axis=-1)
        h = self.hidden
        return networks._Head((h, h), 1, VALUE_GAIN, name="head")(x)[..., 0]


class TwinQ(nn.Module):
    """Two independent Q networks; returns (2, ...)."""

    hidden: int = HIDDEN

    @nn.compact
    def __call__(self, obs: Observation, action: Array) -> Array:
        q1 = QNetwork(self.hidden, name="q1")(obs, action)
        q2 = QNetwork(self.hidden, name="q2")(obs, action)
        return jnp.stack([q1, q2])


def _is_sac(config: Config) -> bool:
    return isinstance(config, SACConfig)


def _actor(config: Config, K: int) -> Actor:
    return Actor(K, 2 if _is_sac(config) else 1, config.hidden)


def _actor_out(params: Params, obs: Observation, config: Config, K: int):
    out = _actor(config, K).apply(params, obs)
    if _is_sac(config):
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
    return jnp.tanh(out), None


def _q(params: Params, obs: Observation, action: Array, config: Config) -> Array:
    return TwinQ(config.hidden).apply(params, obs, action)


def squashed_sample(mean: Array, log_std: Array, noise: Array) -> tuple[Array, Array]:
    """a = tanh(u), u = μ + σ ε; log π(a) = log N(u; μ, σ²) − Σ log(1 − tanh(u)²), the
    correction in the stable form 2 (log 2 − u − softplus(−2u))."""
    u = mean + jnp.exp(log_std) * noise
    correction = jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
    return jnp.tanh(u), gaussian_log_prob(u, mean, log_std) - correction


def policy_action(params: Params, obs: Observation, config: Config) -> Array:
    """Deterministic action in [−1, 1]^K: tanh(μ(o)) for SAC, the actor's output for TD3."""
    K = params["params"]["head"]["out"]["bias"].shape[-1] // (2 if _is_sac(config) else 1)
    mean, _ = _actor_out(params, obs, config, K)
    return jnp.tanh(mean) if _is_sac(config) else mean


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
class TrainState:
    """Everything the off-policy trainer carries (unused fields are None)."""

    actor_params: Params
    critic_params: Params
    target_critic_params: Params
    target_actor_params: Params  # TD3 only
    actor_opt: Any
    critic_opt: Any
    log_alpha: Array  # SAC: log α (learned or fixed)
    alpha_opt: Any
    buffer: Buffer
    env_state: EnvState  # (num_envs, ...)
    obs: Observation  # (num_envs, ...)
    episode_return: Array  # (num_envs,) running Σ −c_t
    episode_length: Array
    key: Array
    step: Array  # () vector steps done
    grad_step: Array  # () gradient steps done

    @property
    def params(self) -> Params:
        return self.actor_params


def init_state(key: Array, scenario: Scenario, config: Config) -> TrainState:
    K, N, C = scenario.num_sensors, config.num_envs, config.capacity
    sizes = env.observation_sizes(scenario)
    dtype = scenario.P1.dtype
    key = as_typed_key(key)
    key, k_actor, k_critic, k_reset = jax.random.split(key, 4)
    dummy = networks.dummy_observation(sizes, dtype)
    actor_params = _actor(config, K).init(k_actor, dummy)
    critic_params = TwinQ(config.hidden).init(k_critic, dummy, jnp.zeros((K,), dtype))
    tx_a, tx_c = optax.adam(config.learning_rate), optax.adam(config.learning_rate)
    env_state, obs = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, N), scenario)
    empty = Observation(*(jnp.zeros((C, s), dtype) for s in sizes))
    buffer = Buffer(
        obs=empty,
        action=jnp.zeros((C, K), dtype),
        reward=jnp.zeros((C,), dtype),
        next_obs=empty,
        terminated=jnp.zeros((C,), bool),
        ptr=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )
    if _is_sac(config):
        init = config.ent_coef_init if config.ent_coef == "auto" else config.ent_coef
        log_alpha = jnp.asarray(math.log(init), dtype)
        alpha_opt = optax.adam(config.learning_rate).init(log_alpha)
        target_actor = None
    else:
        log_alpha, alpha_opt, target_actor = None, None, actor_params
    return TrainState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        target_actor_params=target_actor,
        actor_opt=tx_a.init(actor_params),
        critic_opt=tx_c.init(critic_params),
        log_alpha=log_alpha,
        alpha_opt=alpha_opt,
        buffer=buffer,
        env_state=env_state,
        obs=obs,
        episode_return=jnp.zeros((N,), dtype),
        episode_length=jnp.zeros((N,), jnp.int32),
        key=key,
        step=jnp.zeros((), jnp.int32),
        grad_step=jnp.zeros((), jnp.int32),
    )


# --------------------------------------------------------------------------- updates


def _polyak(target: Params, online: Params, tau: float) -> Params:
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def _target_entropy(config: SACConfig, K: int) -> float:
    return -float(K) if config.target_entropy == "auto" else float(config.target_entropy)


def sac_update(
    state: TrainState, batch: Buffer, key: Array, config: SACConfig
) -> tuple[TrainState, dict[str, Array]]:
    """One SAC gradient step in SB3's order: entropy coefficient, critics, actor, targets."""
    K = batch.action.shape[-1]
    k_pi, k_next = jax.random.split(key)
    tx = optax.adam(config.learning_rate)
    # entropy coefficient (SB3: loss −log α · (log π + target entropy), log π detached)
    mean, log_std = _actor_out(state.actor_params, batch.obs, config, K)
    _, log_pi = squashed_sample(mean, log_std, jax.random.normal(k_pi, mean.shape, mean.dtype))
    log_alpha, alpha_opt = state.log_alpha, state.alpha_opt
    if config.ent_coef == "auto":
        target = _target_entropy(config, K)
        err = jax.lax.stop_gradient(log_pi + target)
        g = jax.grad(lambda la: -jnp.mean(la * err))(log_alpha)
        upd, alpha_opt = tx.update(g, alpha_opt, log_alpha)
        log_alpha = optax.apply_updates(log_alpha, upd)
    alpha = jnp.exp(state.log_alpha)  # SB3 uses the coefficient from before this step
    # critics
    n_mean, n_log_std = _actor_out(state.actor_params, batch.next_obs, config, K)
    noise = jax.random.normal(k_next, n_mean.shape, n_mean.dtype)
    next_a, next_logp = squashed_sample(n_mean, n_log_std, noise)
    q_next = jnp.min(_q(state.target_critic_params, batch.next_obs, next_a, config), axis=0)
    y = batch.reward + config.gamma * (1.0 - batch.terminated) * (q_next - alpha * next_logp)
    y = jax.lax.stop_gradient(y)

    def critic_loss(p: Params) -> tuple[Array, Array]:
        q = _q(p, batch.obs, batch.action, config)
        return 0.5 * jnp.sum(jnp.mean((q - y) ** 2, axis=-1)), jnp.mean(q)

    (c_loss, q_mean), g = jax.value_and_grad(critic_loss, has_aux=True)(state.critic_params)
    upd, critic_opt = tx.update(g, state.critic_opt, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, upd)

    # actor (against the updated critics, as SB3)
    eps = jax.random.normal(k_pi, mean.shape, mean.dtype)

    def actor_loss(p: Params) -> tuple[Array, Array]:
        m, ls = _actor_out(p, batch.obs, config, K)
        a, logp = squashed_sample(m, ls, eps)
        q = jnp.min(_q(critic_params, batch.obs, a, config), axis=0)
        return jnp.mean(alpha * logp - q), -jnp.mean(logp)

    (a_loss, entropy), g = jax.value_and_grad(actor_loss, has_aux=True)(state.actor_params)
    upd, actor_opt = tx.update(g, state.actor_opt, state.actor_params)
    actor_params = optax.apply_updates(state.actor_params, upd)
    state = state.replace(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=_polyak(state.target_critic_params, critic_params, config.tau),
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        log_alpha=log_alpha,
        alpha_opt=alpha_opt,
        grad_step=state.grad_step + 1,
    )
    return state, {
        "critic_loss": c_loss,
        "actor_loss": a_loss,
        "q_mean": q_mean,
        "entropy": entropy,
        "ent_coef": alpha,
    }


def td3_update(
    state: TrainState, batch: Buffer, key: Array, config: TD3Config
) -> tuple[TrainState, dict[str, Array]]:
    """One TD3 gradient step: critics every step; actor and both targets every
    `policy_delay` steps (SB3)."""
    K = batch.action.shape[-1]
    tx = optax.adam(config.learning_rate)
    noise = config.target_policy_noise * jax.random.normal(key, batch.action.shape)
    noise = jnp.clip(noise, -config.target_noise_clip, config.target_noise_clip)
    next_a, _ = _actor_out(state.target_actor_params, batch.next_obs, config, K)
    next_a = jnp.clip(next_a + noise.astype(next_a.dtype), -1.0, 1.0)
    q_next = jnp.min(_q(state.target_critic_params, batch.next_obs, next_a, config), axis=0)
    y = jax.lax.stop_gradient(batch.reward + config.gamma * (1.0 - batch.terminated) * q_next)

    def critic_loss(p: Params) -> tuple[Array, Array]:
        q = _q(p, batch.obs, batch.action, config)
        return jnp.sum(jnp.mean((q - y) ** 2, axis=-1)), jnp.mean(q)

    (c_loss, q_mean), g = jax.value_and_grad(critic_loss, has_aux=True)(state.critic_params)
    upd, critic_opt = tx.update(g, state.critic_opt, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, upd)
    grad_step = state.grad_step + 1

    def actor_loss(p: Params) -> Array:
        a, _ = _actor_out(p, batch.obs, config, K)
        return -jnp.mean(_q(critic_params, batch.obs, a, config)[0])

    def delayed(_: None) -> tuple:
        a_loss, g = jax.value_and_grad(actor_loss)(state.actor_params)
        upd, actor_opt = tx.update(g, state.actor_opt, state.actor_params)
        actor_params = optax.apply_updates(state.actor_params, upd)
        return (
            actor_params,
            actor_opt,
            _polyak(state.target_actor_params, actor_params, config.tau),
            _polyak(state.target_critic_params, critic_params, config.tau),
            a_loss,
        )

    def skip(_: None) -> tuple:
        nan = jnp.full((), jnp.nan, c_loss.dtype)
        return (
            state.actor_params,
            state.actor_opt,
            state.target_actor_params,
            state.target_critic_params,
            nan,
        )

    actor_params, actor_opt, target_actor, target_critic, a_loss = jax.lax.cond(
        grad_step % config.policy_delay == 0, delayed, skip, None
    )
    state = state.replace(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=target_critic,
        target_actor_params=target_actor,
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        grad_step=grad_step,
    )
    return state, {"critic_loss": c_loss, "actor_loss": a_loss, "q_mean": q_mean}


METRIC_LOSSES = {
    "sac": ("critic_loss", "actor_loss", "q_mean", "entropy", "ent_coef"),
    "td3": ("critic_loss", "actor_loss", "q_mean"),
}


def _losses(config: Config) -> tuple[str, ...]:
    return METRIC_LOSSES["sac" if _is_sac(config) else "td3"]


def _nan_mean(x: Array, mask: Array) -> Array:
    mask = mask & jnp.isfinite(x)
    n = jnp.sum(mask)
    return jnp.where(n > 0, jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(n, 1), jnp.nan)


def env_step(
    state: TrainState, scenario: Scenario, config: Config
) -> tuple[TrainState, dict[str, Array]]:
    """One vector step: act, step the environments, store, maybe train."""
    N, K, C = config.num_envs, scenario.num_sensors, config.capacity
    dtype = scenario.P1.dtype
    key, k_act, k_rand, k_env, k_train = jax.random.split(state.key, 5)
    # act
    if _is_sac(config):
        mean, log_std = _actor_out(state.actor_params, state.obs, config, K)
        action, _ = squashed_sample(mean, log_std, jax.random.normal(k_act, (N, K), dtype))
    else:
        a, _ = _actor_out(state.actor_params, state.obs, config, K)
        noise = config.exploration_noise * jax.random.normal(k_act, (N, K), dtype)
        action = jnp.clip(a + noise, -1.0, 1.0)
    random_action = jax.random.uniform(k_rand, (N, K), dtype, -1.0, 1.0)
    warmup = state.step * N < config.learning_starts
    action = jnp.where(warmup, random_action, action)
    # environment
    step_envs = jax.vmap(env.step_autoreset, in_axes=(0, 0, 0, None))
    env_state, next_obs, reward, done, info = step_envs(
        jax.random.split(k_env, N), state.env_state, action, scenario
    )
    expected = jnp.trace(scenario.S @ scenario.V) + info["expected_cost"]
    train_reward = config.reward_scale * (-expected if config.reward == "expected" else reward)
    ep_ret = state.episode_return + reward
    ep_len = state.episode_length + 1
    # store
    b = state.buffer
    idx = (b.ptr + jnp.arange(N)) % C
    put = lambda buf, x: buf.at[idx].set(x)  # noqa: E731
    buffer = Buffer(
        obs=jax.tree.map(put, b.obs, state.obs),
        action=put(b.action, action),
        reward=put(b.reward, train_reward.astype(dtype)),
        next_obs=jax.tree.map(put, b.next_obs, info["final_obs"]),
        terminated=put(b.terminated, info["terminated"]),
        ptr=(b.ptr + N) % C,
        size=jnp.minimum(b.size + N, C),
    )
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
    # train
    update = sac_update if _is_sac(config) else td3_update
    names = _losses(config)

    def train_call(state: TrainState) -> tuple[TrainState, dict[str, Array]]:
        def grad_step(s: TrainState, k: Array) -> tuple[TrainState, dict[str, Array]]:
            k_idx, k_upd = jax.random.split(k)
            i = jax.random.randint(k_idx, (config.batch_size,), 0, s.buffer.size)
            bb = s.buffer
            batch = Buffer(
                obs=jax.tree.map(lambda x: x[i], bb.obs),
                action=bb.action[i],
                reward=bb.reward[i],
                next_obs=jax.tree.map(lambda x: x[i], bb.next_obs),
                terminated=bb.terminated[i].astype(dtype),
                ptr=bb.ptr,
                size=bb.size,
            )
            return update(s, batch, k_upd, config)

        s, m = jax.lax.scan(grad_step, state, jax.random.split(k_train, config.gradient_steps))
        return s, {k: jnp.nanmean(m[k]) for k in names}

    def no_train(state: TrainState) -> tuple[TrainState, dict[str, Array]]:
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


def make_train(config: Config) -> Callable[[Array, Scenario], tuple[TrainState, dict]]:
    """`train(key, scenario) -> (TrainState, metrics)`; a pure function, to jit and vmap.

    metrics: dict of (num_cycles,) arrays, one entry per `log_every` env steps:
    cost (mean c_t over the cycle's training steps), expected_cost (mean tr(SV) +
    tr(M P_t)), episode_return (mean Σ −c_t of the episodes that ended in the cycle,
    NaN if none), episode_length, episodes, the mean losses of the cycle's gradient
    steps (critic_loss, actor_loss, q_mean; SAC also entropy = −mean log π and
    ent_coef α; NaN before training starts), env_steps (after the cycle).
    """

    def cycle(state: TrainState, scenario: Scenario) -> tuple[TrainState, dict[str, Array]]:
        state, per = jax.lax.scan(
            lambda s, _: env_step(s, scenario, config), state, None, length=config.steps_per_cycle
        )
        dtype = per["cost"].dtype
        metrics = {k: _nan_mean(per[k], jnp.ones_like(per[k], bool)) for k in _losses(config)}
        metrics.update(
            cost=jnp.mean(per["cost"]),
            expected_cost=jnp.mean(per["expected_cost"]),
            episode_return=_nan_mean(per["finished_return"], per["done"]),
            episode_length=_nan_mean(per["finished_length"], per["done"]),
            episodes=jnp.sum(per["done"]),
            env_steps=(state.step * config.num_envs).astype(jnp.int32),
        )
        metrics["cost"] = metrics["cost"].astype(dtype)
        return state, metrics

    def train(key: Array, scenario: Scenario) -> tuple[TrainState, dict[str, Array]]:
        state = init_state(key, scenario, config)
        return jax.lax.scan(lambda s, _: cycle(s, scenario), state, None, length=config.num_cycles)

    return train


@functools.lru_cache(maxsize=32)
def _compiled(config: Config, batched: bool, options: tuple[tuple[str, Any], ...]) -> Callable:
    fn = make_train(config)
    return jax.jit(jax.vmap(fn) if batched else fn, compiler_options=dict(options) or None)


def train(
    key: Array, scenario: Scenario, config: Config, compiler_options: dict | None = None
) -> tuple[TrainState, dict[str, Array]]:
    """`make_train(config)(key, scenario)` under `jit`, compiled once per config and shapes."""
    options = tuple(sorted((compiler_options or {}).items()))
    return _compiled(config, False, options)(key, scenario)


def train_many(
    keys: Array, scenarios: Scenario, config: Config, compiler_options: dict | None = None
) -> tuple[TrainState, dict[str, Array]]:
    """`jax.vmap` of `train` over the leading axis of `keys` (and of `scenarios`, a
    `scenario.stack`; an unbatched scenario is shared)."""
    n = keys.shape[0]
    if scenarios.Phi.ndim == 2:
        scenarios = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), scenarios)
    elif scenarios.Phi.shape[0] != n:
        raise ValueError(f"train_many: {n} keys but {scenarios.Phi.shape[0]} scenarios")
    options = tuple(sorted((compiler_options or {}).items()))
    return _compiled(config, True, options)(keys, scenarios)


# --------------------------------------------------------------------------- acting


def make_actor(state: TrainState, config: Config) -> Callable[[Observation], Array]:
    """The trained deterministic actor obs -> action in [−1, 1]^K."""
    params = state.actor_params
    return lambda obs: policy_action(params, obs, config)


def agent_scheme(state: TrainState, config: Config) -> allocation.Scheme:
    """The trained agent as an allocation scheme (key, EnvState, scenario) -> B: the
    deterministic action mapped by `env.action_to_bandwidth` (eq. B_k)."""
    return allocation.policy_scheme(make_actor(state, config))


@functools.partial(jax.jit, static_argnames=("config", "episodes"))
def _evaluate_jit(scenario: Scenario, state: TrainState, config: Config, key: Array, episodes):
    metrics = episode_metrics(scenario, agent_scheme(state, config), key, episodes)
    return summarize(metrics), metrics["cost"]


def evaluate_offpolicy(
    scenario: Scenario,
    state: TrainState,
    config: Config,
    key: Array,
    episodes: int = 1000,
    name: str = "",
) -> EvalResult:
    """Evaluate a trained SAC/TD3 agent with the common evaluator (same key → same draws
    as every other scheme); `name` defaults to "sac" / "td3"."""
    _check_episodes(episodes)
    summary, episode_cost = _evaluate_jit(scenario, state, config, key, episodes)
    label = name or ("sac" if _is_sac(config) else "td3")
    return _result(label, summary, episode_cost, episodes)
