"""Action maps and auto-reset: the wrappers every trainer and adapter puts around the loop.

`env.step_bandwidth(key, state, B, scenario)` is the one step of the loop. An agent
acts in its own action space; an *action map* turns its action into bandwidths
(model §1.2), and *auto-reset* starts a fresh episode where one ended (for
trainers; evaluation never resets). Both are plain function wrappers, composable
in the style of gymnax's auto-resetting step and brax's ``Wrapper``:

    step = with_auto_reset(with_action_map(action_to_bandwidth))
    state, obs, reward, done, info = step(key, state, action, scenario)

`agent_step(action, auto_reset)` returns the composed step for a named action type, and
`vmapped_agent_step(action)` the auto-resetting step over a batch of environments, which
draws fresh episodes only in cycles where one ended (`vmap_auto_reset`, same numbers).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from sc3jax.loop.env import EnvState, Observation, reset, step_bandwidth
from sc3jax.loop.scenario import Scenario

Array = jax.Array
StepResult = tuple[EnvState, Observation, Array, Array, dict[str, Any]]
#: step(key, state, action, scenario) -> (state, obs, reward, done, info)
StepFn = Callable[[Array, EnvState, Array, Scenario], StepResult]
#: action_map(action (..., K), B_max) -> bandwidths (..., K) in Hz
ActionMap = Callable[[Array, Array], Array]


def action_to_bandwidth(action: Array, B_max: Array) -> Array:
    """B_k = (a_k + 1) / Σ_i (a_i + 1) · B_max, a clipped to [−1, 1]; equal split if Σ = 0
    (paper eq. B_k, model §1.2). Leading axes of `action` are kept."""
    w = jnp.clip(action, -1.0, 1.0) + 1.0
    total = jnp.sum(w, axis=-1, keepdims=True)
    K = action.shape[-1]
    share = jnp.where(total > 0, w / jnp.where(total > 0, total, 1.0), 1.0 / K)
    return share * B_max


def shares_to_action(shares: Array) -> Array:
    """An action a ∈ [−1, 1]^K whose eq. B_k split is `shares` (..., K) on the simplex:
    a_k = 2 w_k / max_i w_i − 1, so `action_to_bandwidth(shares_to_action(w), B_max)` is
    w · B_max (the inverse of eq. B_k up to its scale invariance)."""
    return 2.0 * shares / jnp.max(shares, axis=-1, keepdims=True) - 1.0


def schedule_to_bandwidth(mask: Array, B_max: Array) -> Array:
    """Transmission schedule → bandwidths (model §1.2, §3.7): the sensors with
    mask_k > 0.5 split B_max equally, the others get 0; none scheduled → B = 0 for all
    (no transmission this cycle). `mask` (..., K); leading axes are kept."""
    active = (mask > 0.5).astype(jnp.result_type(mask, float))
    n = jnp.sum(active, axis=-1, keepdims=True)
    return active * (B_max / jnp.maximum(n, 1.0))


#: Action types of the agents: "allocation" (a ∈ [−1, 1]^K, eq. B_k) and "scheduling"
#: (a 0/1 mask, the scheduled sensors split B_max equally).
ACTION_MAPS: dict[str, ActionMap] = {
    "allocation": action_to_bandwidth,
    "scheduling": schedule_to_bandwidth,
}


def get_action_map(action: str) -> ActionMap:
    """The action map registered under `action`; unknown names raise a `ValueError`."""
    try:
        return ACTION_MAPS[action]
    except KeyError:
        raise ValueError(f"action: must be one of {tuple(ACTION_MAPS)}, got {action!r}") from None


def with_action_map(action_map: ActionMap, step: Callable = step_bandwidth) -> StepFn:
    """`step` driven by an agent's action: B = action_map(action, B_max), then `step`.

    Args:
      action_map: maps an action (K,) and B_max to bandwidths (K,).
      step: a bandwidth-driven step (default `env.step_bandwidth`).

    Returns:
      step(key, state, action, scenario) -> (state, obs, reward, done, info).
    """

    def step_action(key: Array, state: EnvState, action: Array, scenario: Scenario):
        return step(key, state, action_map(action, scenario.B_max), scenario)

    return step_action


def with_auto_reset(step: StepFn) -> StepFn:
    """`step`, then a fresh `env.reset` where the episode ended (for trainers).

    The key is split into (step key, reset key). The returned state and observation
    are the next episode's first ones where done; the pre-reset observation is in
    info["final_obs"] (needed to bootstrap the value at truncation, model §1.10).

    Args:
      step: step(key, state, action, scenario) without reset.

    Returns:
      The auto-resetting step, same signature.
    """

    def step_auto(key: Array, state: EnvState, action: Array, scenario: Scenario):
        k_step, k_reset = jax.random.split(key)
        next_state, obs, reward, done, info = step(k_step, state, action, scenario)
        state, obs_out = _reset_where_done(done, reset(k_reset, scenario), (next_state, obs))
        return state, obs_out, reward, done, {**info, "final_obs": obs}

    return step_auto


def _reset_where_done(done: Array, fresh: tuple, stepped: tuple) -> tuple:
    """`fresh` where `done` (leading axes of `done` broadcast over each leaf), else `stepped`."""

    def pick(a: Array, b: Array) -> Array:
        return jnp.where(done.reshape(done.shape + (1,) * (a.ndim - done.ndim)), a, b)

    return jax.tree.map(pick, fresh, stepped)


def vmap_auto_reset(step: StepFn) -> StepFn:
    """`jax.vmap(with_auto_reset(step))` over environments, with the same numbers bit for
    bit, that draws the fresh episodes only in cycles where some environment's episode
    ended (`lax.cond` on any(done)): the per-environment form draws a reset every cycle
    and throws it away unless done, which was a third of the env-only step's time.

    Args:
      step: a per-environment step(key, state, action, scenario) without reset.

    Returns:
      step(keys (N,), states, actions (N, ...), scenario) over N environments; under a
      further vmap (seeds) the cond becomes a select, i.e. the per-environment cost.
    """
    batched_step = jax.vmap(step, in_axes=(0, 0, 0, None))
    batched_reset = jax.vmap(reset, in_axes=(0, None))

    def step_auto(keys: Array, states: EnvState, actions: Array, scenario: Scenario):
        split = jax.vmap(jax.random.split)(keys)
        next_state, obs, reward, done, info = batched_step(split[:, 0], states, actions, scenario)
        stepped = (next_state, obs)
        states, obs_out = jax.lax.cond(
            jnp.any(done),
            lambda: _reset_where_done(done, batched_reset(split[:, 1], scenario), stepped),
            lambda: stepped,
        )
        return states, obs_out, reward, done, {**info, "final_obs": obs}

    return step_auto


def agent_step(action: str = "allocation", auto_reset: bool = False) -> StepFn:
    """The step of an agent with action type `action` (see `ACTION_MAPS`), optionally
    auto-resetting; the same function object for the same arguments however they are
    spelled (positional, keyword, default), so a jitted caller compiles it once."""
    return _agent_step(action, bool(auto_reset))


@functools.cache
def _agent_step(action: str, auto_reset: bool) -> StepFn:
    step = with_action_map(get_action_map(action))
    return with_auto_reset(step) if auto_reset else step


def vmapped_agent_step(action: str = "allocation") -> StepFn:
    """The auto-resetting step of an agent over a batch of environments
    (`vmap_auto_reset`): what the trainers' rollouts call; cached like `agent_step`."""
    return _vmapped_agent_step(action)


@functools.cache
def _vmapped_agent_step(action: str) -> StepFn:
    return vmap_auto_reset(with_action_map(get_action_map(action)))


#: The allocation agent's step (action a ∈ [−1, 1]^K, no reset): what the adapters drive.
step = agent_step("allocation")
