"""Analytic policy gradients through the expected-cost recursion, registered as "apg"
(model §6.3).

    config = APGConfig()                                   # defaults sized at 50 kHz
    state, metrics = agents.train(key, scenario, config)   # jitted, cached per config
    bound = agents.as_scheme(state, config)                # the deterministic actor

The loop is differentiable end to end: the expected cost of a cycle, tr(S V) + tr(M P_t)
(model §1.12), is a smooth function of the allocation through the finite-blocklength
rate, the distortion and the Kalman covariance recursion (model §1.3–1.6, §1.9), and the
allocation is a smooth function of the actor's parameters. So instead of estimating a
policy gradient from sampled returns (PPO, SAC, TD3), this trainer back-propagates the
cost itself, as SHAC (Xu et al. 2022) and brax's APG do for physics:

- the actor is the off-policy agents' (`offpolicy.Actor`: the paper's three-path trunk and
  a Dense(h)-tanh-Dense(h)-tanh-Dense(K) head) with a = tanh(f(o)) ∈ (−1, 1)^K, so every
  share (a_k + 1) / Σ_i (a_i + 1) of the paper's eq. B_k is a smooth function of f;
- `num_envs` auto-resetting environments run `window` cycles per gradient step; the loss
  is the mean expected cost of those cycles, its gradient flows through every cycle of the
  window (truncated back-propagation: the window's first state is a constant), through
  P_{t+1|t} into the next observation and the next allocation;
- the covariance recursion is `schemes.planning.posterior` / `predict` (the √π-free form:
  finite gradients at π_k = 0); the environment's own step (`env.step_bandwidth`, with
  auto-reset) draws the true state, measurements and the next channel, and its P is
  replaced by the differentiable one (the same value up to rounding); a reset cuts the
  gradient (P = P₁);
- the Rayleigh draws |h|² are exogenous (they do not depend on the allocation), so
  sampling them is already a reparameterisation, and the true state, measurement and
  process noises are fixed draws of the cycle's key: the gradient is the exact pathwise
  (reparameterised) derivative of the window's cost, also through the simulated x̂ (an
  input of the actor, and of the distortion in the `second_moment` signal-variance mode,
  model §1.4), tested against finite differences in float64;
- Adam on the clipped gradient (optax); a step with a non-finite gradient is skipped
  (`optax.apply_if_finite`), so a deep fade or a diverging episode cannot poison the actor;
- optional observation normalisation (running statistics updated after each window, held
  constant inside it, as PPO's `normalize_obs`).

Learn the planner, deploy the network: `distill(key, scenario, config, teacher="mpc")`
trains a fresh actor to reproduce a planner's shares on the states it visits itself
(DAgger), and `fine_tune(state, scenario, config)` continues with the analytic gradient.

No critic: the window's expected costs are the whole objective (SHAC's learned tail value
is left out: at 100 kHz a window of 32 cycles trained no better than 16, model §6.3).
Everything runs as one `lax.scan` over gradient steps inside one `jit`; `train` is a pure
function of (key, scenario): `jax.vmap` over seeds and stacked scenarios works.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from sc3jax.agents.core import (
    ConfigChecker,
    as_typed_key,
    masked_mean,
    report_every,
    scan_records,
    scanned_train,
)
from sc3jax.agents.networks import HIDDEN, TokenActor, dummy_observation
from sc3jax.agents.normalization import RunningStats
from sc3jax.agents.offpolicy import Actor
from sc3jax.agents.registry import AgentSpec, register_agent
from sc3jax.agents.tokens import (
    NUM_FEATURES,
    NUM_PRIOR_FEATURES,
    PRIOR_FLOOR,
    PRIOR_KEYS,
    dummy_tokens,
    prior_shares,
    sensor_tokens,
    with_prior,
)
from sc3jax.loop.env import EnvState, Observation, observation_sizes, observe, reset, step_bandwidth
from sc3jax.loop.reward import cost_floor
from sc3jax.loop.scenario import Scenario
from sc3jax.loop.wrappers import action_to_bandwidth, shares_to_action, with_auto_reset
from sc3jax.schemes import planning
from sc3jax.schemes.episode import scheme_key
from sc3jax.schemes.registry import Scheme, causal_scheme_names, get_scheme, is_causal_scheme

Array = jax.Array
Params = Any

#: Actor networks: the paper's three-path trunk (`offpolicy.Actor`, fixed K) or the
#: sensor-token network (`networks.TokenActor`, any K; its features are scaled by
#: construction, so it takes no observation normalisation).
NETWORKS = ("three_path", "tokens")
#: Named configurations: "default" is the class defaults; "best" (`sc3jax train`'s agent
#: below `MANY_SENSORS` sensors) the same trainer for 3906 gradient steps of 32
#: environments (2e6 env steps, five times the defaults'), which beats mpc with 3/3 seeds
#: where 4e5 tied it (100 kHz, T = 2 ms; README "The best learned allocator"); "tokens"
#: the sensor-token actor (model §6.4), which transfers across K; "greedy_residual" and
#: "mpc_residual" that actor correcting the scheme's own allocation, the latter for 100
#: gradient steps (mpc runs in every training cycle): at K = n = 10 it beats mpc with 3/3
#: seeds at 75, 100 and 150 kHz where "best" ties it, and ties it at 200 kHz;
#: "mpc_residual_keyed" plans its prior on the cycle's scheme key (fresh paths, mpc's own
#: in an evaluation) at learning rate 3e-3: it beats mpc at 200 kHz, 3/3, and at 150 kHz
#: for 1 of 3 (README); "mpc_residual_floor" plans on that key at learning rate 1e-3 with
#: the prior floor 1e-7 (`sc3jax train`'s primary from `MANY_SENSORS` sensors on, below).
_TOKENS = {"network": "tokens", "normalize_obs": False}
_MPC_RESIDUAL = {**_TOKENS, "prior": "mpc", "total_steps": 51_200, "num_envs": 32}
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "best": {"total_steps": 2_000_000, "num_envs": 32},
    "tokens": _TOKENS,
    "greedy_residual": {**_TOKENS, "prior": "greedy"},
    "mpc_residual": _MPC_RESIDUAL,
    "mpc_residual_keyed": {**_MPC_RESIDUAL, "prior_key": "scheme", "learning_rate": 3e-3},
    "mpc_residual_floor": {**_MPC_RESIDUAL, "prior_key": "scheme", "prior_floor": 1e-7},
}
#: From this many sensors on, `sc3jax train` trains "mpc_residual_floor" by default (and
#: "best" beside it, kept only where it beats it on validation episodes): at
#: K = n = 10 the network alone ("best") ties mpc at 75–200 kHz, this correction of mpc
#: beats it with 3/3 seeds at all 8 budgets of the K = 10 figure, 10–200 kHz (README "The
#: best learned allocator"; at 30 kHz "best" beats the correction, 3/3). The line is the
#: fewest sensors where "best" was seen not to beat mpc: at K = n = 5 it ties mpc at 10
#: and 20 kHz, at K = n = 7, 20 kHz it trails it by 0.7 %; at 20 kHz at both the
#: correction beats mpc (conditional cost, 2/2) and is kept; at K = 4 (the paper's 9
#: points, and n = 4 of the K = 10 system at 20 kHz) and at K = n = 6 (10, 20 kHz) "best"
#: beats mpc. Its training plans with mpc in every cycle, so it takes longer, the more
#: so the more sensors.
MANY_SENSORS = 5
#: Largest `APGConfig.prior_floor`: a floor at the equal share of 100 sensors.
MAX_PRIOR_FLOOR = 1e-2


def measured_best_preset(scenario: Scenario) -> str:
    """The preset `sc3jax train` trains when none is named (`AgentSpec.preset_for`).

    Args:
      scenario: the scenario it trains in.

    Returns:
      "best" below `MANY_SENSORS` sensors, where it beats greedy and mpc at every
      point measured (K = 4: the paper's 9, 20 kHz of the K = 10 system at n = 4);
      "mpc_residual_floor" from there on (at K = n = 5 and 7, 20 kHz it beats mpc in
      the conditional cost where "best" ties it and trails it by 0.7 %; at K = n = 10
      it beats both with 3/3 seeds at 10, 20, 30, 50, 75, 100, 150 and 200 kHz, where
      "mpc_residual" ties mpc at 200 kHz, "mpc_residual_keyed" for 2 of 3 seeds at
      150 kHz and "best" at 75-200 kHz; "best" beats it at 30 kHz)."""
    return "mpc_residual_floor" if scenario.num_sensors >= MANY_SENSORS else "best"


def validation_challengers(scenario: Scenario) -> tuple[str, ...]:
    """The presets `sc3jax train` trains beside `measured_best_preset` when none is named
    (`AgentSpec.challengers_for`), keeping one only where it beats that preset on
    validation episodes (`evaluation.selection`).

    Args:
      scenario: the scenario it trains in.

    Returns:
      ("best",) from `MANY_SENSORS` sensors on: at K = n = 10 it beats the correction of
      mpc at 30 kHz (3/3 seeds) and ties it at 50 and 100 kHz, at a tenth of its
      training time (at 20 kHz: K = n = 6, beats it and is kept; K = n = 5 and 7,
      trails it); () below, where "best" itself is the primary."""
    return ("best",) if scenario.num_sensors >= MANY_SENSORS else ()


#: The float fields `train_many` can trace (arithmetic only).
TRACEABLE = ("learning_rate", "max_grad_norm")
#: Consecutive non-finite gradients `optax.apply_if_finite` skips before it applies one.
MAX_SKIPPED_STEPS = 1000


@dataclasses.dataclass(frozen=True)
class APGConfig:
    """Hyperparameters of the analytic-policy-gradient trainer (model §6.3). Frozen and
    hashable: a static argument of the compiled trainer."""

    total_steps: int = 400_000  # environment steps (cycles × environments)
    num_envs: int = 64
    window: int = 16  # cycles per gradient step (truncated back-propagation)
    learning_rate: float = 1e-3
    # linear decay of the step size to 0 over the distillation and gradient steps (PPO's
    # `anneal_lr`); off by default: at K = n = 10 it trained no better (README)
    anneal_lr: bool = False
    adam_eps: float = 1e-8
    max_grad_norm: float = 1.0
    hidden: int = HIDDEN
    normalize_obs: bool = True
    obs_clip: float = 10.0
    progress_every: int = 0  # host progress line every N gradient steps (0: silent)
    # DAgger steps from the causal scheme `teacher` before the analytic gradient (0: none;
    # their env steps come on top of total_steps): learn the planner, then fine-tune
    distill_steps: int = 0
    # Adam steps on each DAgger step's labels: more learning per costly teacher label
    distill_epochs: int = 1
    teacher: str = "mpc"
    network: str = "three_path"  # NETWORKS
    # a causal scheme whose allocation the token actor corrects (residual policy, model
    # §6.4; "": none): shares softmax(log w_prior + z), the prior's at the start
    prior: str = ""
    # the prior's planning key (PRIOR_KEYS): "fixed" key 0 every cycle (preset
    # mpc_residual); fresh paths each cycle keyed by the observed channel ("observation") or by
    # the allocator's cycle key ("scheme": mpc's own in an evaluation on the same key)
    prior_key: str = "fixed"
    # floor of a prior share in the residual logits, log(max(w, prior_floor)): what a
    # sensor the prior switches off still gets, below every rate's onset. 1e-4 (the presets)
    # costs ~1.3e-5 of tr(M P_t) per cycle against mpc at K = 10, 200 kHz; 1e-7 ~1e-8
    # (README, `experiments.prior_floor`)
    prior_floor: float = PRIOR_FLOOR

    def __post_init__(self) -> None:
        check = ConfigChecker(self)
        check.ints(("total_steps", "num_envs", "window", "hidden", "distill_epochs"), 1)
        check.ints(("progress_every", "distill_steps"), 0)
        causal = ", ".join(causal_scheme_names())
        check.require(is_causal_scheme(self.teacher), "teacher",
                      f"must be a causal registered scheme ({causal})")  # fmt: skip
        check.bools(("normalize_obs", "anneal_lr"))
        check.choice("network", NETWORKS)
        check.unnormalised_tokens()
        if self.prior:
            check.require(self.network == "tokens", "prior", "needs network 'tokens'")
            check.require(is_causal_scheme(self.prior), "prior",
                          f"must be '' or a causal registered scheme ({causal})")  # fmt: skip
        check.choice("prior_key", PRIOR_KEYS)
        check.require(self.prior or self.prior_key == "fixed", "prior_key",
                      "needs a prior (it keys the prior's planner)")  # fmt: skip
        check.positive(("learning_rate", "adam_eps", "max_grad_norm", "obs_clip"))
        check.interval("prior_floor", 0.0, MAX_PRIOR_FLOOR, closed_low=False)
        # applied in float32, where a tiny floor rounds to 0 (log 0 in the logits)
        check.require(np.float32(self.prior_floor) > 0, "prior_floor",
                      "must be > 0 in float32, the dtype it is applied in")  # fmt: skip
        check.require(self.prior or self.prior_floor == PRIOR_FLOOR, "prior_floor",
                      "needs a prior (it floors the prior's shares)")  # fmt: skip
        check.require(
            self.total_steps >= self.batch_size,
            "total_steps",
            f"must be >= num_envs * window = {self.batch_size}",
        )

    @property
    def batch_size(self) -> int:
        """Environment steps per gradient step, num_envs × window."""
        return self.num_envs * self.window

    @property
    def num_updates(self) -> int:
        """Gradient steps: total_steps // (num_envs · window)."""
        return self.total_steps // self.batch_size

    @property
    def optimizer_steps(self) -> int:
        """Adam steps of a run: the distillation's and the gradient steps."""
        return self.distill_steps * self.distill_epochs + self.num_updates


@struct.dataclass
class TrainState:
    """Everything `train` carries from one gradient step to the next."""

    actor_params: Params
    opt_state: Any
    obs_stats: RunningStats
    env_state: EnvState  # (num_envs, ...)
    episode_return: Array  # (num_envs,) running Σ −c_t
    episode_length: Array  # (num_envs,)
    key: Array
    update: Array  # () gradient steps done


def make_optimizer(config: APGConfig) -> optax.GradientTransformation:
    """Adam on the globally clipped gradient, its step size constant or (`anneal_lr`)
    decayed linearly to 0 over every step; non-finite gradients skip the step."""
    lr: Any = config.learning_rate
    if config.anneal_lr:
        lr = optax.linear_schedule(lr, 0.0, config.optimizer_steps)
    inner = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm), optax.adam(lr, eps=config.adam_eps)
    )
    return optax.apply_if_finite(inner, MAX_SKIPPED_STEPS)


def actor_action(
    params: Params,
    obs: Observation,
    stats: RunningStats,
    config: APGConfig,
    scenario: Scenario,
    key: Array | None = None,
) -> Array:
    """a = tanh(f(o)) ∈ (−1, 1)^K, o normalised first when `config.normalize_obs`; the
    token network reads `sensor_tokens(o, scenario)` instead (model §6.4), and with a
    `config.prior` corrects that scheme's shares w: a = `shares_to_action`(softmax(log
    max(w, prior_floor) + f)), the prior planning with `key` (obs's batch axes) where
    `config.prior_key` is "scheme"."""
    if config.prior:
        prior = prior_shares(obs, scenario, config.prior, config.prior_key, key)
        tokens = with_prior(sensor_tokens(obs, scenario), prior)
        correction = TokenActor(config.hidden, out_gain=0.0).apply(params, tokens)
        return shares_to_action(residual_shares(prior, correction, config.prior_floor))
    if config.network == "tokens":
        return jnp.tanh(TokenActor(config.hidden).apply(params, sensor_tokens(obs, scenario)))
    if config.normalize_obs:
        obs = stats.normalize(obs, config.obs_clip)
    K = obs.channel.shape[-1]
    return jnp.tanh(Actor(K, 1, config.hidden).apply(params, obs))


def residual_shares(prior: Array, correction: Array, floor: float) -> Array:
    """softmax(log max(w, floor) + z) over the last axis: the residual policy's shares
    (model §6.4), the prior's w (floored) where the correction z is zero."""
    return jax.nn.softmax(jnp.log(jnp.maximum(prior, floor)) + correction, axis=-1)


def init_actor(key: Array, scenario: Scenario, config: APGConfig) -> Params:
    """Fresh actor parameters (policy gain 0.01: the equal split) for `config.network`;
    with a `config.prior` a zero output layer (the prior's allocation)."""
    dtype = scenario.P1.dtype
    if config.prior:
        dummy = dummy_tokens(dtype, num_features=NUM_FEATURES + NUM_PRIOR_FEATURES)
        return TokenActor(config.hidden, out_gain=0.0).init(key, dummy)
    if config.network == "tokens":
        return TokenActor(config.hidden).init(key, dummy_tokens(dtype))
    dummy = dummy_observation(observation_sizes(scenario), dtype)
    return Actor(scenario.num_sensors, 1, config.hidden).init(key, dummy)


# jitted: op by op, a network's initialisation compiles each of its dozens of ops
@functools.partial(jax.jit, static_argnames=("config",))
def init_state(key: Array, scenario: Scenario, config: APGConfig) -> TrainState:
    """A fresh actor (policy gain 0.01: it starts at the equal split), Adam state, unit
    observation statistics and `num_envs` reset environments."""
    key = as_typed_key(key)
    key, k_actor, k_reset = jax.random.split(key, 3)
    sizes = observation_sizes(scenario)
    dtype = scenario.P1.dtype
    params = init_actor(k_actor, scenario, config)
    keys = jax.random.split(k_reset, config.num_envs)
    env_state, _ = jax.vmap(reset, in_axes=(0, None))(keys, scenario)
    return TrainState(
        actor_params=params,
        opt_state=make_optimizer(config).init(params),
        obs_stats=RunningStats.create(sizes, dtype),
        env_state=env_state,
        episode_return=jnp.zeros((config.num_envs,), dtype),
        episode_length=jnp.zeros((config.num_envs,), jnp.int32),
        key=key,
        update=jnp.zeros((), jnp.int32),
    )


def differentiable_cycle(
    params: Params,
    stats: RunningStats,
    key: Array,
    env_state: EnvState,
    scenario: Scenario,
    config: APGConfig,
) -> tuple[EnvState, dict[str, Array]]:
    """One cycle of one environment, differentiable in `params` (see the module docstring).

    Returns:
      (next state, with P_{t+1|t} from the differentiable recursion unless the episode
      was reset; record: expected_cost tr(M P_t), cost c_t, done, obs, and the state
      the cycle started from).
    """
    s = scenario
    obs = observe(env_state, s)
    # the prior's key as an evaluation gives it (independent of the environment's draws)
    action = actor_action(params, obs, stats, config, s, scheme_key(key))
    B = action_to_bandwidth(action, s.B_max)
    P_post = planning.posterior(env_state.P, env_state.xhat, env_state.h2, B, s)
    next_state, _, _, done, info = with_auto_reset(step_bandwidth)(key, env_state, B, s)
    # the environment's own P is kept only where it was reset (P₁, no gradient), so its
    # covariance update needs no backward pass (a fifth to a third of a gradient step)
    P_next = jnp.where(done, jax.lax.stop_gradient(next_state.P), planning.predict(P_post, s))
    record = {"expected_cost": planning.expected_cost(P_post, s), "cost": info["cost"],
              "done": done, "obs": obs, "state": env_state}  # fmt: skip
    return next_state.replace(P=P_next), record


def window_loss(
    params: Params,
    stats: RunningStats,
    env_state: EnvState,
    keys: Array,
    scenario: Scenario,
    config: APGConfig,
) -> tuple[Array, tuple[EnvState, dict[str, Array]]]:
    """Mean expected cost tr(M P_t) over `window` cycles of `num_envs` environments
    (keys (window, num_envs)), and (the last state, the per-cycle records)."""
    cycle = jax.vmap(differentiable_cycle, in_axes=(None, None, 0, 0, None, None))

    def step(state: EnvState, keys_t: Array) -> tuple[EnvState, dict[str, Array]]:
        return cycle(params, stats, keys_t, state, scenario, config)

    last, records = jax.lax.scan(step, env_state, keys)
    return jnp.mean(records["expected_cost"]), (last, records)


def _window_keys(key: Array, config: APGConfig) -> Array:
    """(window, num_envs) keys of one window's cycles."""
    return jax.random.split(key, config.batch_size).reshape(config.window, config.num_envs)


def _adam_step(
    params: Params, opt_state: Any, grads: Params, config: APGConfig
) -> tuple[Params, Any]:
    """One step of `make_optimizer` (clipped Adam, skipped where not finite) on `grads`."""
    updates, opt_state = make_optimizer(config).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def _after_window(
    state: TrainState,
    env_state: EnvState,
    records: dict[str, Array],
    key: Array,
    config: APGConfig,
) -> tuple[TrainState, Array, Array]:
    """The state after a window (observation statistics, episode counters, environments,
    key; parameters and `update` unchanged), and per cycle the return and length of each
    episode that ended there."""
    stats = state.obs_stats
    if config.normalize_obs:
        stats = stats.update(jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]),
                                          records["obs"]))  # fmt: skip
    ep_ret, ep_len, finished_ret, finished_len = _episode_returns(state, records)
    state = state.replace(obs_stats=stats, env_state=env_state, episode_return=ep_ret,
                          episode_length=ep_len, key=key)  # fmt: skip
    return state, finished_ret, finished_len


def update_step(
    state: TrainState, scenario: Scenario, config: APGConfig
) -> tuple[TrainState, dict[str, Array]]:
    """One gradient step: a window of cycles, back-propagated, one Adam step."""
    key, k_env = jax.random.split(state.key)
    grad_fn = jax.value_and_grad(window_loss, has_aux=True)
    (loss, (env_state, records)), grads = grad_fn(
        state.actor_params, state.obs_stats, state.env_state, _window_keys(k_env, config),
        scenario, config,
    )  # fmt: skip
    params, opt_state = _adam_step(state.actor_params, state.opt_state, grads, config)
    state, finished_ret, finished_len = _after_window(
        state.replace(actor_params=params, opt_state=opt_state), env_state, records, key, config
    )
    state = state.replace(update=state.update + 1)
    dtype = loss.dtype
    grad_norm = optax.tree.norm(grads)
    metrics = {
        "expected_cost": cost_floor(scenario) + loss,
        "cost": jnp.mean(records["cost"]),
        "grad_norm": grad_norm,
        "skipped": jnp.logical_not(jnp.isfinite(grad_norm)).astype(dtype),
        "episode_return": masked_mean(finished_ret, records["done"]),
        "episode_length": masked_mean(finished_len.astype(dtype), records["done"]),
        "episodes": jnp.sum(records["done"]),
        # the distillation's windows (`start_state`) are env steps too
        "env_steps": (state.update + config.distill_steps) * config.batch_size,
    }
    report_every("apg", state.update, metrics, config)
    return state, metrics


def _episode_returns(
    state: TrainState, records: dict[str, Array]
) -> tuple[Array, Array, Array, Array]:
    """Running returns Σ −c_t and lengths after the window, and per cycle the return and
    length of each episode that ended there (0 elsewhere)."""

    def step(carry: tuple[Array, Array], x: tuple[Array, Array]) -> tuple[tuple, tuple]:
        ret, length = carry
        cost, done = x
        ret, length = ret - cost, length + 1
        out = (jnp.where(done, ret, 0.0), jnp.where(done, length, 0))
        return (jnp.where(done, 0.0, ret), jnp.where(done, 0, length)), out

    carry = (state.episode_return, state.episode_length)
    (ret, length), (finished_ret, finished_len) = jax.lax.scan(
        step, carry, (records["cost"], records["done"])
    )
    return ret, length, finished_ret, finished_len


def make_step(config: APGConfig) -> Callable[[TrainState, Scenario], tuple[TrainState, dict]]:
    """``step(state, scenario)``: one `update_step`, one metrics record."""
    return lambda state, scenario: update_step(state, scenario, config)


# --------------------------------------------------------------------------- distillation


def distill_step(
    state: TrainState, scenario: Scenario, config: APGConfig, teacher: Scheme
) -> tuple[TrainState, dict[str, Array]]:
    """One DAgger step: the current actor drives the environments for a window (as in
    `update_step`); the teacher (a planner, e.g. mpc) labels every visited state with its
    bandwidth shares; `config.distill_epochs` Adam steps on the mean squared difference
    between the actor's shares (a_k + 1) / Σ(a_i + 1) and the teacher's B_k / Σ B_i on
    those labels (`distill_loss`: before the first)."""
    key, k_env, k_teacher = jax.random.split(state.key, 3)
    keys = _window_keys(k_env, config)
    _, (env_state, records) = window_loss(
        state.actor_params, state.obs_stats, state.env_state, keys, scenario, config
    )
    visited = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), records["state"])
    obs = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), records["obs"])
    teacher_keys = jax.random.split(k_teacher, config.batch_size)
    B = jax.vmap(teacher, in_axes=(0, 0, None))(teacher_keys, visited, scenario)
    target = planning.bandwidth_shares(B)

    prior_keys = jax.vmap(scheme_key)(keys.reshape(-1))

    def loss(params: Params) -> Array:
        action = actor_action(params, obs, state.obs_stats, config, scenario, prior_keys)
        shares = action_to_bandwidth(action, 1.0)
        return jnp.mean(jnp.sum((shares - target) ** 2, axis=-1))

    def epoch(carry: tuple[Params, Any], _) -> tuple[tuple[Params, Any], Array]:
        value, grads = jax.value_and_grad(loss)(carry[0])
        return _adam_step(*carry, grads, config), value

    (params, opt_state), values = jax.lax.scan(
        epoch, (state.actor_params, state.opt_state), None, length=config.distill_epochs
    )
    state, _, _ = _after_window(
        state.replace(actor_params=params, opt_state=opt_state), env_state, records, key, config
    )
    return state, {"distill_loss": values[0], "expected_cost": cost_floor(scenario)
                   + jnp.mean(records["expected_cost"])}  # fmt: skip


@functools.partial(jax.jit, static_argnames=("config", "teacher", "updates"))
def distill(
    key: Array, scenario: Scenario, config: APGConfig, teacher: str = "mpc", updates: int = 50
) -> tuple[TrainState, dict[str, Array]]:
    """Learn the planner, deploy the network (DAgger): a fresh actor, then `updates`
    `distill_step`s with the registered scheme `teacher` as the label of every state the
    actor visits. Continue with `fine_tune` (the analytic gradient from there); a config
    with `distill_steps` does both in `train` (`start_state`).

    Returns:
      (train state, metrics (updates,): distill_loss, expected_cost of the rollouts).
    """
    if not is_causal_scheme(teacher):
        raise ValueError(f"teacher: must be a causal scheme (e.g. mpc, greedy), got {teacher!r}")
    step = lambda s, _: distill_step(s, scenario, config, get_scheme(teacher))  # noqa: E731
    return jax.lax.scan(step, init_state(key, scenario, config), None, length=updates)


def start_state(key: Array, scenario: Scenario, config: APGConfig) -> TrainState:
    """The state training starts from: a fresh one, or with `config.distill_steps` the
    actor distilled from `config.teacher` (DAgger)."""
    if not config.distill_steps:
        return init_state(key, scenario, config)
    return distill(key, scenario, config, config.teacher, config.distill_steps)[0]


@functools.partial(jax.jit, static_argnames=("config",))
def fine_tune(
    state: TrainState, scenario: Scenario, config: APGConfig
) -> tuple[TrainState, dict[str, Array]]:
    """`config.num_updates` APG gradient steps from `state` (e.g. a `distill`ed actor; its
    env steps are counted in the metrics where `config.distill_steps` says how many)."""
    return scan_records(make_step(config), state, scenario, config.num_updates)


def policy_params(state: TrainState) -> tuple[Params, RunningStats]:
    """(actor params, observation statistics): what `policy_action` needs."""
    return state.actor_params, state.obs_stats


def policy_action(
    policy: tuple[Params, RunningStats],
    obs: Observation,
    config: APGConfig,
    scenario: Scenario | None = None,
    key: Array | None = None,
) -> Array:
    """The deterministic action tanh(f(o)) ∈ (−1, 1)^K (model §3.6 `drl`); the token
    network needs the `scenario` it allocates in (any number of sensors); `key` is the
    cycle's scheme key, which a prior with prior_key "scheme" plans with."""
    params, stats = policy
    if config.network == "tokens" and scenario is None:
        raise ValueError("policy_action: the token network reads the scenario; pass scenario=")
    return actor_action(params, obs, stats, config, scenario, key)


#: `train(key, scenario) -> (TrainState, metrics)`: `num_updates` gradient steps as one
#: `lax.scan`; metrics: (num_updates,) arrays of expected_cost (mean tr(SV) + tr(M P_t)
#: of the window, the loss plus the floor), cost (mean sampled c_t), grad_norm (before
#: clipping), skipped (1 where the gradient was not finite), episode_return,
#: episode_length, episodes and env_steps.
make_train = scanned_train(start_state, make_step, lambda config: config.num_updates)

AGENT = register_agent(
    AgentSpec(
        name="apg",
        config_type=APGConfig,
        presets=PRESETS,
        make_train=make_train,
        init_state=init_state,
        start_state=start_state,
        make_step=make_step,
        num_records=lambda config: config.num_updates,
        policy_params=policy_params,
        policy_action=policy_action,
        traceable=TRACEABLE,
        default_preset="best",
        preset_for=measured_best_preset,
        challengers_for=validation_challengers,
        reads_scenario=lambda config: config.network == "tokens",
        reads_key=lambda config: bool(config.prior) and config.prior_key == "scheme",
    )
)
