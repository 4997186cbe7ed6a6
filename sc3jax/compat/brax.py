"""The SC3 closed loop as a Brax environment (``brax.envs.base.Env``), for brax's trainers.

    from brax.training.agents.ppo import train as ppo
    from sc3jax.compat.brax import SC3BraxEnv

    env = SC3BraxEnv(paper_scenario())
    make_policy, params, metrics = ppo.train(
        env, num_timesteps=..., episode_length=env.episode_length
    )
    scheme = brax_scheme(make_policy(params, deterministic=True))   # -> sc3jax.evaluate

Requires ``brax`` (pinned ``brax==0.14.2``, extra ``sc3jax[interop]``); only this module imports it.

State (``brax.envs.base.State``):

- ``pipeline_state``: the `sc3jax.loop.env.EnvState` (x, x̂, P, |h|², t, counters);
- ``obs``: float32 (K + n + n(n+1)/2,), the groups of `env.Observation` concatenated as
  ``[channel | xhat | cov]`` (same layout as `sc3jax.compat.gym.SC3GymEnv`, `split_obs`
  cuts it);
- ``reward``: the training reward of every sc3jax trainer (`sc3jax.loop.reward`, model
  §1.12): ``−c_t`` (``reward="sampled"``) or ``−(tr(SV) + tr(M P_t))``
  (``reward="expected"``), times ``reward_scale``;
- ``done``: 1.0 on early termination only. Truncation at the horizon is left to brax's
  ``EpisodeWrapper`` (every brax trainer adds it: pass ``episode_length=env.episode_length``,
  i.e. ``scenario.horizon``), which then sets ``info["truncation"]`` so that PPO can
  bootstrap; EnvState.t keeps counting past the horizon if a longer episode is asked for.
- ``metrics``: cost, state_cost, input_cost, expected_cost, throughput (Σ_k D_k) of the cycle,
  and nonfinite_action (1.0 when the action had a non-finite entry: those entries act as 0,
  since a compiled step cannot refuse a value without a host sync; a wrong shape is
  refused when traced);
- ``info``: ``rng`` (the key of the next cycle) and ``first_pipeline_state`` / ``first_obs``
  (see below).

Randomness lives in ``info["rng"]``: every `step` splits it and stores the remainder, so
process noise, measurement noise and channel draws are fresh every cycle. brax's
``AutoResetWrapper`` (0.14.2) restores only ``pipeline_state`` and ``obs`` on done, from
``info["first_pipeline_state"]`` / ``info["first_obs"]`` that it cached at `reset`; ``info``
(and so ``rng``) is never restored. Replaying that cached state would start every episode
of an environment slot from the same x_1 and channel. So `step` itself overwrites
``info["first_pipeline_state"]`` / ``info["first_obs"]`` every cycle with a fresh
`sc3jax.loop.env.reset` drawn from the advancing key: whatever the wrapper swaps in when an
episode ends (by termination or by the EpisodeWrapper's truncation) is a new, independent
initial state whose observation matches it. (Re-drawing the state only when a step sees
t == 0 would not do: the channel is observed, so the policy would already have acted on
the stale channel.) Cost: one `reset` per step (a 4×4 eigh and K channel draws).

The loop is differentiable in the action (Kalman filter, FBL rate, LQR control), so
``jax.grad`` of the reward through `step` is defined and brax's analytic policy gradient
(``brax.training.agents.apg``) applies; the gradient w.r.t. a sensor's action is zero where
its bandwidth is below the rate onset (no bits get through).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from sc3jax.loop import env as sc3env
from sc3jax.loop.reward import REWARDS, make_training_reward
from sc3jax.loop.scenario import Scenario
from sc3jax.loop.wrappers import action_to_bandwidth
from sc3jax.loop.wrappers import step as allocation_step
from sc3jax.schemes.registry import Scheme

Array = jax.Array
METRICS = ("cost", "state_cost", "input_cost", "expected_cost", "throughput", "nonfinite_action")
_F32_MAX = float(jnp.finfo(jnp.float32).max)


@jax.custom_vjp
def grad_guard(x: Any) -> Any:
    """Identity whose backward pass replaces non-finite cotangents by 0.

    The step's gradient w.r.t. the bandwidth is NaN where a sensor's bandwidth is
    positive but below its rate onset (0·∞ in the FBL-rate / √π chain); guarding the action
    and the incoming state of every step keeps one such cycle from poisoning a whole
    back-propagated trajectory (brax APG): that cycle just contributes no gradient."""
    return x


def _guard_fwd(x: Any) -> tuple[Any, None]:
    return x, None


def _guard_bwd(_: None, g: Any) -> tuple[Any]:
    def clean(c: Any) -> Any:
        if jnp.issubdtype(c.dtype, jnp.inexact):
            return jnp.where(jnp.isfinite(c), c, 0.0)
        return c  # float0 cotangents of integer fields

    return (jax.tree.map(clean, g),)


grad_guard.defvjp(_guard_fwd, _guard_bwd)


def flat_obs(obs: sc3env.Observation) -> Array:
    """``[channel | xhat | cov]`` as float32, non-finite entries clipped to ±float32 max."""
    flat = jnp.concatenate([obs.channel, obs.xhat, obs.cov], axis=-1).astype(jnp.float32)
    return jnp.nan_to_num(flat, nan=0.0, posinf=_F32_MAX, neginf=-_F32_MAX)


def split_obs(flat: Array, scenario: Scenario) -> sc3env.Observation:
    """Inverse of `flat_obs` (leading axes kept)."""
    K, n, m = sc3env.observation_sizes(scenario)
    return sc3env.Observation(flat[..., :K], flat[..., K : K + n], flat[..., K + n : K + n + m])


class SC3BraxEnv(Env):
    """One SC3 loop as a ``brax.envs.base.Env`` (see the module docstring)."""

    def __init__(
        self,
        scenario: Scenario,
        reward: str = "sampled",
        reward_scale: float = 1.0,
        safe_grad: bool = True,
    ):
        if reward not in REWARDS:
            raise ValueError(f"reward: must be one of {REWARDS}, got {reward!r}")
        if scenario.Phi.ndim != 2:
            raise ValueError("SC3BraxEnv: expected an unbatched scenario")
        self.scenario = scenario
        self.reward = reward
        self.reward_scale = float(reward_scale)
        self.safe_grad = bool(safe_grad)

    # --- brax.envs.base.Env -----------------------------------------------------------

    @property
    def observation_size(self) -> int:
        return sum(sc3env.observation_sizes(self.scenario))

    @property
    def action_size(self) -> int:
        return self.scenario.num_sensors

    @property
    def backend(self) -> str:
        return "sc3jax"

    @property
    def episode_length(self) -> int:
        """The scenario's horizon: pass it as brax's ``episode_length``."""
        return self.scenario.horizon

    def _fresh(self, key: Array) -> tuple[sc3env.EnvState, Array]:
        es, obs = sc3env.reset(key, self.scenario)
        return es, flat_obs(obs)

    def reset(self, rng: Array) -> State:
        k_state, k_next = jax.random.split(rng)
        es, obs = self._fresh(k_state)
        zero = jnp.zeros((), jnp.float32)
        info = {"rng": k_next, "first_pipeline_state": es, "first_obs": obs}
        return State(
            pipeline_state=es,
            obs=obs,
            reward=zero,
            done=zero,
            metrics={name: zero for name in METRICS},
            info=info,
        )

    def step(self, state: State, action: Array) -> State:
        """One cycle. A wrongly shaped action is refused when traced (a ValueError); a
        non-finite action cannot be refused without a host sync inside the compiled
        program, so its non-finite entries act as 0 and the `nonfinite_action` metric
        reports the cycle (1.0)."""
        if jnp.shape(action) != (self.action_size,):
            raise ValueError(f"SC3BraxEnv.step: action must have shape ({self.action_size},) "
                             f"per environment, got {jnp.shape(action)}")  # fmt: skip
        k_step, k_fresh, k_next = jax.random.split(state.info["rng"], 3)
        finite = jnp.isfinite(action)
        action = jnp.where(finite, action, 0.0)
        es_in = state.pipeline_state
        if self.safe_grad:
            es_in, action = grad_guard((es_in, action))
        es, obs, reward, _, info = allocation_step(k_step, es_in, action, self.scenario)
        reward, _ = make_training_reward(self.reward, self.reward_scale, self.scenario)(
            reward, info
        )
        reward = reward.astype(jnp.float32)
        reward = jnp.nan_to_num(reward, nan=-_F32_MAX, posinf=_F32_MAX, neginf=-_F32_MAX)
        fresh_es, fresh_obs = self._fresh(k_fresh)
        metrics = {
            "cost": info["cost"],
            "state_cost": info["state_cost"],
            "input_cost": info["input_cost"],
            "expected_cost": info["expected_cost"],
            "throughput": jnp.sum(info["throughput"]),
            "nonfinite_action": jnp.any(~finite).astype(jnp.float32),
        }
        new_info = {
            **state.info,
            "rng": k_next,
            "first_pipeline_state": fresh_es,
            "first_obs": fresh_obs,
        }
        return state.replace(
            pipeline_state=es,
            obs=flat_obs(obs),
            reward=reward,
            done=info["terminated"].astype(jnp.float32),
            # keep keys other wrappers added (EvalWrapper's "reward"): a scan carry
            metrics={**state.metrics, **{k: v.astype(jnp.float32) for k, v in metrics.items()}},
            info=new_info,
        )


def brax_scheme(policy: Callable[[Array, Array], tuple[Array, Any]]) -> Scheme:
    """A brax inference function ``policy(obs, key) -> (action, extras)`` (e.g.
    ``make_policy(params, deterministic=True)`` of ppo/sac/apg) as an sc3jax allocation
    scheme, for `sc3jax.evaluate`: B = eq. B_k of the action on the flat
    observation. The scheme's own key is passed to the policy (unused when deterministic)."""

    def scheme(k: Array, state: sc3env.EnvState, scenario: Scenario) -> Array:
        obs = flat_obs(sc3env.observe(state, scenario))
        action, _ = policy(obs, k)
        return action_to_bandwidth(action.astype(state.h2.dtype), scenario.B_max)

    return scheme
