"""Proximal policy optimisation for the bandwidth allocation agent (SPEC §4; paper §III-C,
Table II, Algorithm 1).

    config = PPOConfig()                       # the paper's settings
    state, metrics = make_train(config)(key, scenario)     # pure; jit / vmap it
    state, metrics = train(key, scenario, config)          # jitted, cached per config
    states, metrics = train_many(keys, scenarios, config)  # vmap over a leading axis
    action = policy_action(state.params, obs, config, state.obs_stats)
    actor = make_actor(state, config)                      # obs -> action
    scheme = agent_scheme(state, config)                   # (key, env state, scenario) -> B

Everything (rollouts, GAE, all epochs of all updates) runs as one `lax.scan` over
updates inside one `jit`; `train` is a pure function of (key, scenario), so
`jax.vmap` over seeds and over stacked scenarios (`scenario.stack`) works.

Algorithm, following Stable-Baselines3 (SB3) wherever the paper is silent:

- rollouts: `num_envs` environments (`env.step_autoreset`, vmapped), `num_steps`
  steps each per update; actions a ~ N(μ(o), diag σ²) with a state-independent
  log σ, clipped to [−1, 1] for the environment, the log-prob taken at the
  unclipped sample (as SB3);
- advantages: GAE(γ, λ) (`compute_gae`); at a truncation (episode reached the
  horizon) the value of the pre-reset observation `info["final_obs"]` is
  bootstrapped, at a termination (unstable loop, SPEC §1) it is not;
- losses (`ppo_loss`): clipped surrogate (paper eq. L^CLIP) with advantages
  normalised per minibatch, value loss vf_coef · mean((V − R)²) (SB3's form, no ½,
  no value clipping), entropy bonus ent_coef · H;
- optimiser: optax.chain(clip_by_global_norm(max_grad_norm), adam(lr, eps));
  `epochs` passes over the rollout in shuffled minibatches of `minibatch_size`.

Scheduling (`PPOConfig.action="scheduling"`, SPEC §3 `scheduling`): the actor head's K
outputs are Bernoulli logits ℓ; the sampled 0/1 mask m (sensor k transmits iff m_k = 1)
goes to the environment as B = `allocation.schedule_to_bandwidth(m, B_max)` (equal split
over the active sensors, B = 0 when none is active) through `env.step_bandwidth`;
log π(m|o) = Σ_k log Bernoulli(m_k; σ(ℓ_k)), entropy Σ_k H(σ(ℓ_k)); the deterministic
action is m = (ℓ > 0). The network's `log_std` is then unused. The default
`action="allocation"` is the Gaussian policy above, unchanged.

Rewards (`PPOConfig.reward`): "sampled" is the environment's r_t = −c_t;
"expected" is −(tr(S V) + tr(M P_t)), the per-cycle cost the LQG separation
identity of SPEC §1 attributes to this cycle's allocation (the same long-run
objective, up to the end-of-episode term E[x_{N+1}^T S x_{N+1}], with far lower
variance); both multiplied by `reward_scale`. The defaults (sampled, scale 1,
no normalisation) are the paper's / SB3's; they leave the critic far from the
returns' scale (explained variance ≈ 0) and the actor learns from normalised
Monte-Carlo-like advantages; reward_scale 0.01–0.1, the expected reward and
`normalize_obs` each train a better agent (see the report of
`experiments/ppo_quality.py`). Optional observation
normalisation keeps SB3 `VecNormalize`-style running mean/variance per
observation group inside the train state (updated every step, clipped to
±`obs_clip`).

Performance note (CPU): XLA's multi-threaded Eigen makes the environment's
tiny batched 4×4 matrix products ~40× slower than single-threaded; set
``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false`` before JAX starts (see
`experiments/bench_ppo.py`) for ~3× faster rollouts. `FAST_COMPILE` halves the
compile time of short runs (tests).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from sc3jax import allocation, env, networks
from sc3jax.env import EnvState, Observation
from sc3jax.scenario import Scenario

Array = jax.Array
Params = Any

REWARDS = ("sampled", "expected")
#: Action types (`PPOConfig.action`): "allocation" — a diagonal Gaussian a ∈ R^K mapped to
#: bandwidths by the paper's eq. B_k (SPEC §3 `drl`); "scheduling" — K Bernoulli actions
#: (which sensors transmit), active sensors split B_max equally (SPEC §3 `scheduling`).
ACTIONS = ("allocation", "scheduling")
LOG_2PI = math.log(2 * math.pi)


#: Named configurations: "paper" is SPEC §4 as it stands; "tuned" adds the training-signal
#: options that measured best at 50 kHz (expected-cost reward, reward scale 0.1, observation
#: normalisation: mean cost ≈ 3.05 vs ≈ 3.8–4.1 for "paper", see experiments/ppo_quality.py).
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "tuned": {"reward": "expected", "reward_scale": 0.1, "normalize_obs": True},
}


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (SPEC §4: paper Table II, SB3 defaults elsewhere).

    Frozen and hashable: it is a static argument of the compiled trainer.
    """

    total_steps: int = 400_000
    learning_rate: float = 2e-4
    anneal_lr: bool = False  # linear decay to 0 (SB3 default: constant)
    num_envs: int = 1
    num_steps: int = 2048
    minibatch_size: int = 256
    epochs: int = 10
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    adam_eps: float = 1e-5
    normalize_advantages: bool = True  # per minibatch, (A − mean) / (std + 1e-8)
    network: str = "three_path"  # networks.NETWORKS
    hidden: int = networks.HIDDEN
    reward: str = "sampled"  # REWARDS
    reward_scale: float = 1.0
    normalize_obs: bool = False
    obs_clip: float = 10.0  # SB3 VecNormalize clip_obs
    progress_every: int = 0  # host progress line every N updates (0: silent), see _report_progress
    action: str = "allocation"  # ACTIONS

    def __post_init__(self) -> None:
        def check(ok: bool, name: str, rule: str) -> None:
            if not ok:
                raise ValueError(f"PPOConfig.{name}: {rule}, got {getattr(self, name)!r}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def is_real(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        for name in ("total_steps", "num_envs", "num_steps", "minibatch_size", "epochs", "hidden"):
            check(
                is_int(getattr(self, name)) and getattr(self, name) >= 1,
                name,
                "must be an int >= 1",
            )
        check(
            is_int(self.progress_every) and self.progress_every >= 0,
            "progress_every",
            "must be an int >= 0",
        )
        for name in ("anneal_lr", "normalize_advantages", "normalize_obs"):
            check(isinstance(getattr(self, name), bool), name, "must be a bool")
        for name in (
            "learning_rate",
            "clip",
            "max_grad_norm",
            "adam_eps",
            "reward_scale",
            "obs_clip",
        ):
            v = getattr(self, name)
            check(is_real(v) and v > 0, name, "must be a finite number > 0")
        for name in ("ent_coef", "vf_coef"):
            v = getattr(self, name)
            check(is_real(v) and v >= 0, name, "must be a finite number >= 0")
        check(is_real(self.gamma) and 0 < self.gamma <= 1, "gamma", "must lie in (0, 1]")
        check(
            is_real(self.gae_lambda) and 0 <= self.gae_lambda <= 1,
            "gae_lambda",
            "must lie in [0, 1]",
        )
        check(self.network in networks.NETWORKS, "network", f"must be one of {networks.NETWORKS}")
        check(self.reward in REWARDS, "reward", f"must be one of {REWARDS}")
        check(self.action in ACTIONS, "action", f"must be one of {ACTIONS}")
        check(
            self.total_steps >= self.batch_size,
            "total_steps",
            f"must be >= num_envs * num_steps = {self.batch_size}",
        )
        check(
            self.minibatch_size <= self.batch_size and self.batch_size % self.minibatch_size == 0,
            "minibatch_size",
            f"must divide num_envs * num_steps = {self.batch_size}",
        )

    @property
    def batch_size(self) -> int:
        """Transitions per update, num_envs × num_steps."""
        return self.num_envs * self.num_steps

    @property
    def num_minibatches(self) -> int:
        return self.batch_size // self.minibatch_size

    @property
    def num_updates(self) -> int:
        """total_steps // (num_envs · num_steps) (SB3 rounds up; 195 for the paper)."""
        return self.total_steps // self.batch_size


# --------------------------------------------------------------------------- observation stats


@struct.dataclass
class RunningStats:
    """Running mean / variance of each observation group (SB3 `RunningMeanStd`)."""

    mean: Observation
    var: Observation
    count: Array

    @classmethod
    def create(cls, sizes: tuple[int, ...], dtype: Any = jnp.float32) -> RunningStats:
        zeros = Observation(*(jnp.zeros((s,), dtype) for s in sizes))
        ones = Observation(*(jnp.ones((s,), dtype) for s in sizes))
        return cls(zeros, ones, jnp.asarray(1e-4, dtype))

    def update(self, batch: Observation) -> RunningStats:
        """Chan et al.'s parallel update with a batch (B, ...) of observations."""
        n = jnp.asarray(jax.tree.leaves(batch)[0].shape[0], self.count.dtype)
        total = self.count + n
        b_mean = jax.tree.map(lambda x: jnp.mean(x, 0), batch)
        b_var = jax.tree.map(lambda x: jnp.var(x, 0), batch)
        delta = jax.tree.map(jnp.subtract, b_mean, self.mean)
        mean = jax.tree.map(lambda m, d: m + d * n / total, self.mean, delta)
        var = jax.tree.map(
            lambda v, bv, d: (v * self.count + bv * n + d**2 * self.count * n / total) / total,
            self.var,
            b_var,
            delta,
        )
        return RunningStats(mean, var, total)

    def normalize(self, obs: Observation, clip: float) -> Observation:
        return jax.tree.map(
            lambda x, m, v: jnp.clip((x - m) / jnp.sqrt(v + 1e-8), -clip, clip),
            obs,
            self.mean,
            self.var,
        )


def _maybe_normalize(
    stats: RunningStats | None, obs: Observation, config: PPOConfig
) -> Observation:
    if config.normalize_obs and stats is not None:
        return stats.normalize(obs, config.obs_clip)
    return obs


# --------------------------------------------------------------------------- state, pieces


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
    obs: Observation  # as the policy saw it (normalised if configured)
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


def gaussian_log_prob(x: Array, mean: Array, log_std: Array) -> Array:
    """log N(x; μ, diag σ²) summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * LOG_2PI, axis=-1)


def gaussian_entropy(log_std: Array) -> Array:
    """Entropy of the diagonal Gaussian, Σ_k (½ log 2πe + log σ_k)."""
    return jnp.sum(0.5 + 0.5 * LOG_2PI + log_std, axis=-1)


def bernoulli_log_prob(mask: Array, logits: Array) -> Array:
    """Σ_k log Bernoulli(m_k; σ(ℓ_k)) = Σ_k [m_k log σ(ℓ_k) + (1 − m_k) log σ(−ℓ_k)]."""
    return jnp.sum(
        mask * jax.nn.log_sigmoid(logits) + (1.0 - mask) * jax.nn.log_sigmoid(-logits), axis=-1
    )


def bernoulli_entropy(logits: Array) -> Array:
    """Entropy of K independent Bernoullis, Σ_k [softplus(ℓ_k) − σ(ℓ_k) ℓ_k]
    (= Σ_k −p log p − (1 − p) log(1 − p), p = σ(ℓ))."""
    return jnp.sum(jax.nn.softplus(logits) - jax.nn.sigmoid(logits) * logits, axis=-1)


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
    """L = L^CLIP + vf_coef · mean((V − R)²) − ent_coef · H (SPEC §4); returns (L, pieces)."""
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


def _nan_mean(x: Array, mask: Array) -> Array:
    n = jnp.sum(mask)
    return jnp.where(n > 0, jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(n, 1), jnp.nan)


# --------------------------------------------------------------------------- trainer


def _apply(params: Params, obs: Observation, config: PPOConfig) -> tuple[Array, Array, Array]:
    K = params["params"]["log_std"].shape[-1]
    return networks.apply(params, obs, config.network, K, config.hidden)


def as_typed_key(key: Array) -> Array:
    """Accept both `jax.random.key` (typed) and legacy `PRNGKey` (uint32) keys."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key
    return jax.random.wrap_key_data(key)


class _Progress:
    """Host-side display state of the progress line (first report time, last print)."""

    start: float = 0.0
    start_steps: float = 0.0
    last: float = 0.0


def _report_progress(update: Array, env_steps: Array, cost: Array, every: int, total: int) -> None:
    """Print `steps/total, steps/s, mean cost`, at most every 2 s (via jax.debug.callback).

    The rate counts from the first report, so compilation is not in it. Under
    `train_many` the values arrive batched over agents: their mean is shown.
    """
    import time

    now = time.perf_counter()
    steps = float(np.mean(env_steps))
    if int(np.max(update)) <= every:
        _Progress.start, _Progress.start_steps, _Progress.last = now, steps, 0.0
    if now - _Progress.last < 2.0 and steps < total:
        return
    _Progress.last = now
    rate = (steps - _Progress.start_steps) / max(now - _Progress.start, 1e-9)
    rate_text = f"{rate:>8.0f} steps/s" if steps > _Progress.start_steps else " " * 16
    print(f"[ppo] {steps:>9.0f}/{total} env-steps  {rate_text}  "
          f"mean cost {float(np.nanmean(cost)):.4g}", flush=True)  # fmt: skip


def init_state(key: Array, scenario: Scenario, config: PPOConfig) -> TrainState:
    """Fresh network (SPEC §4 init), optimiser, observation stats and `num_envs` reset envs."""
    K, N = scenario.num_sensors, config.num_envs
    sizes = env.observation_sizes(scenario)
    dtype = scenario.P1.dtype
    key = as_typed_key(key)
    key, k_init, k_reset = jax.random.split(key, 3)
    params = networks.init_params(k_init, config.network, sizes, K, config.hidden)
    env_state, obs = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, N), scenario)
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


def _step_schedule_autoreset(
    key: Array, state: EnvState, mask: Array, scenario: Scenario
) -> tuple[EnvState, Observation, Array, Array, dict[str, Any]]:
    """`env.step_autoreset` for a scheduling action: the 0/1 mask (K,) → bandwidths
    (`allocation.schedule_to_bandwidth`) → `env.step_bandwidth`; same key splits."""
    B = allocation.schedule_to_bandwidth(mask, scenario.B_max)
    return env.step_bandwidth_autoreset(key, state, B, scenario)


def collect_rollout(
    key: Array, state: TrainState, scenario: Scenario, config: PPOConfig
) -> tuple[TrainState, Transition]:
    """`num_steps` steps of the `num_envs` auto-reset environments under the current policy.

    Returns the state advanced (envs, episode counters, obs stats) and the
    transitions, time-major (num_steps, num_envs, ...). The action noise and the
    environment keys are drawn for the whole rollout up front (fewer ops per step).
    """
    N, T, K = config.num_envs, config.num_steps, scenario.num_sensors
    dtype = scenario.P1.dtype
    tr_SV = jnp.trace(scenario.S @ scenario.V)
    scheduling = config.action == "scheduling"
    step_fn = _step_schedule_autoreset if scheduling else env.step_autoreset
    step_envs = jax.vmap(step_fn, in_axes=(0, 0, 0, None))
    params = state.params

    def env_step(carry: tuple, x: tuple[Array, Array]) -> tuple[tuple, Transition]:
        stats, env_state, obs, ep_ret, ep_len = carry
        noise, env_keys = x
        if config.normalize_obs:
            stats = stats.update(obs)
        pobs = _maybe_normalize(stats, obs, config)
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
        expected = tr_SV + info["expected_cost"]
        train_reward = -expected if config.reward == "expected" else reward
        ep_ret = ep_ret + reward
        ep_len = ep_len + 1
        tr = Transition(
            obs=pobs,
            action=action,
            log_prob=log_prob,
            value=value,
            reward=config.reward_scale * train_reward,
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
        noise = jax.random.uniform(k_noise, (T, N, K), dtype)
    else:
        noise = jax.random.normal(k_noise, (T, N, K), dtype)
    env_keys = jax.random.split(k_env, T * N).reshape(T, N)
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
    _, _, boot = _apply(params, _maybe_normalize(state.obs_stats, boot_obs, config), config)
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
        episode_return=_nan_mean(traj.finished_return, traj.done),
        episode_length=_nan_mean(traj.finished_length.astype(dtype), traj.done),
        episodes=jnp.sum(traj.done),
        cost=jnp.mean(traj.cost),
        expected_cost=jnp.mean(traj.expected_cost),
        explained_variance=jnp.where(
            var_ret > 0, 1.0 - jnp.var(ret - traj.value) / var_ret, jnp.nan
        ),
        env_steps=(state.update + 1) * config.batch_size,
    )
    state = state.replace(params=params, opt_state=opt_state, key=key, update=state.update + 1)
    if config.progress_every:
        jax.lax.cond(
            (state.update % config.progress_every == 0) | (state.update == config.num_updates),
            lambda: jax.debug.callback(
                _report_progress,
                state.update,
                metrics["env_steps"],
                metrics["cost"],
                config.progress_every,
                config.total_steps,
            ),  # fmt: skip
            lambda: None,
        )
    return state, metrics


def make_train(config: PPOConfig) -> Callable[[Array, Scenario], tuple[TrainState, dict]]:
    """`train(key, scenario) -> (TrainState, metrics)`: all `num_updates` updates as one
    `lax.scan`; a pure function, to jit and vmap.

    metrics: dict of (num_updates,) arrays, one entry per update:
    episode_return (mean Σ −c_t of the episodes that ended in the update, NaN if
    none), episode_length, episodes, cost (mean c_t over the rollout),
    expected_cost (mean tr(SV) + tr(M P_t)), policy_loss, value_loss, entropy,
    approx_kl, clip_fraction (means over all epochs × minibatches),
    explained_variance (of the rollout values), env_steps (after the update).
    """

    def train(key: Array, scenario: Scenario) -> tuple[TrainState, dict[str, Array]]:
        state = init_state(key, scenario, config)
        body = lambda s, _: update_step(s, scenario, config)  # noqa: E731
        return jax.lax.scan(body, state, None, length=config.num_updates)

    return train


#: `compiler_options` for short runs (tests, smoke checks): about half the XLA:CPU compile
#: time, a little slower to run.
FAST_COMPILE = {"xla_backend_optimization_level": 0}


@functools.lru_cache(maxsize=32)
def _compiled(config: PPOConfig, batched: bool, options: tuple[tuple[str, Any], ...]) -> Callable:
    fn = make_train(config)
    return jax.jit(jax.vmap(fn) if batched else fn, compiler_options=dict(options) or None)


def train(
    key: Array, scenario: Scenario, config: PPOConfig, compiler_options: dict | None = None
) -> tuple[TrainState, dict[str, Array]]:
    """`make_train(config)(key, scenario)` under `jit`, compiled once per config and shapes
    (`compiler_options` are passed to XLA, e.g. `FAST_COMPILE`)."""
    options = tuple(sorted((compiler_options or {}).items()))
    return _compiled(config, False, options)(key, scenario)


def train_many(
    keys: Array, scenarios: Scenario, config: PPOConfig, compiler_options: dict | None = None
) -> tuple[TrainState, dict[str, Array]]:
    """Train len(keys) agents in one program: `jax.vmap` of `train` over the leading axis of
    `keys` and of `scenarios` (a `scenario.stack`); an unbatched scenario is shared by all
    keys. Results carry that leading axis."""
    n = keys.shape[0]
    if scenarios.Phi.ndim == 2:
        scenarios = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), scenarios)
    elif scenarios.Phi.shape[0] != n:
        raise ValueError(f"train_many: {n} keys but {scenarios.Phi.shape[0]} scenarios")
    options = tuple(sorted((compiler_options or {}).items()))
    return _compiled(config, True, options)(keys, scenarios)


# --------------------------------------------------------------------------- acting


def policy_action(
    params: Params,
    obs: Observation,
    config: PPOConfig,
    obs_stats: RunningStats | None = None,
) -> Array:
    """Deterministic action: the Gaussian mean μ(o) clipped to [−1, 1] (SPEC §3 `drl`);
    for `action="scheduling"` the 0/1 mask `logits > 0` (the most likely schedule).

    `obs` may carry leading batch axes. `obs_stats` (the train state's) is required
    when the agent was trained with `normalize_obs`, ignored otherwise.
    """
    if config.normalize_obs and obs_stats is None:
        raise ValueError("policy_action: config.normalize_obs is set, pass the obs_stats")
    mean, _, _ = _apply(params, _maybe_normalize(obs_stats, obs, config), config)
    if config.action == "scheduling":
        return (mean > 0).astype(mean.dtype)
    return jnp.clip(mean, -1.0, 1.0)


def make_actor(state: TrainState, config: PPOConfig) -> Callable[[Observation], Array]:
    """The trained actor as a function obs -> action (deterministic, normalisation included):
    an allocation action in [−1, 1]^K, or a 0/1 schedule mask for `action="scheduling"`."""
    params, stats = state.params, state.obs_stats
    return lambda obs: policy_action(params, obs, config, stats)


def agent_scheme(state: TrainState, config: PPOConfig) -> allocation.Scheme:
    """The trained agent as an allocation scheme (key, EnvState, scenario) -> B, for either
    action type: `allocation.policy_scheme` (eq. B_k) of the actor, or
    `allocation.schedule_scheme` (equal split over the scheduled sensors)."""
    actor = make_actor(state, config)
    if config.action == "scheduling":
        return allocation.schedule_scheme(actor)
    return allocation.policy_scheme(actor)
