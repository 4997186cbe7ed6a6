"""Online deployment at the hub: a trained actor plus the digital twin (paper §III-E),
for every registered agent (model §1.5–1.9, §3.6).

Per control cycle t the hub (EIH)

1. estimates the channel |h_{k,t}|² (pilots) and calls ``B = alloc.allocate(h2)``:
   the actor's deterministic action on o_t = {h, x̂_{t|t-1}, P_{t|t-1}}
   (`env.observe` scaling, observation normalisation included) mapped to
   bandwidths by the agent's action map (eq. B_k, or the schedule's equal split);
2. sends B to the sensors, receives their readings ỹ (K,) and calls
   ``u = alloc.update(y, B, h2)``: the Kalman update with the total-noise
   precisions π_k that B and h2 imply (`env.link_precision`), the LQR input
   u = −G x̂_t, and the prediction of the next prior x̂_{t+1|t}, P_{t+1|t}.

Reading format. `update` takes the real readings ỹ_k = c_k^T x + w_k + n_k
as the hub decodes them. It forms the whitened innovation √π_k (ỹ_k − c_k^T x̂)
itself; a sensor whose reading carries no information (π_k = 0, e.g. B_k = 0
or a zero rate) or whose reading is missing (NaN / ±inf: a lost packet or a
silent sensor) gets exactly zero gain, and the covariance update treats it as
not measured (π_k = 0), so P stays consistent. `update_whitened` takes the
whitened innovation instead (the form `env.step_bandwidth` simulates).

`cycle(y, B, h2, h2_next) -> (u, B_next)` fuses `update` of this cycle with
`allocate` of the next one in a single compiled call (one dispatch instead of
two). It is valid when the next channel estimate is known when the readings
arrive (e.g. pilots carried with the data packets); otherwise call `update`
and `allocate` separately. u is the same either way.

Underneath are pure functions for functional use (`make_allocate`,
`make_update`, `make_cycle`, and `update_fn`, the jitted update with the
scenario and the twin (x̂, P) passed explicitly). The class holds the twin
and the last update's info (`info`: throughput, precision π, posterior x̂_t,
P_t, expected_cost) and jits these with the actor parameters and the scenario
closed over and the info packed into one array, because every argument or result
leaf costs dispatch time (latency: experiments/bench_online.py, README).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sc3jax import agents
from sc3jax.agents import checkpoint
from sc3jax.loop import control, env
from sc3jax.loop.scenario import Scenario
from sc3jax.loop.wrappers import action_to_bandwidth

Array = jax.Array


def _twin_state(xhat: Array, P: Array, h2: Array) -> env.EnvState:
    """An EnvState carrying only what the hub knows (x is unknown: x̂ stands in, unused)."""
    zero = jnp.zeros((), jnp.int32)
    return env.EnvState(xhat, xhat, P, h2, zero, zero, jnp.zeros((), bool))


def make_allocate(
    actor: Callable[[env.Observation], Array],
    scenario: Scenario,
    action_map: Callable[[Array, Array], Array] = action_to_bandwidth,
) -> Callable[[Array, Array, Array], Array]:
    """Pure ``allocate(xhat, P, h2) -> B`` (K,): the actor's scheme on the twin's prior."""

    def allocate(xhat: Array, P: Array, h2: Array) -> Array:
        obs = env.observe(_twin_state(xhat, P, h2), scenario)
        return action_map(actor(obs), scenario.B_max)

    return allocate


def make_update(scenario: Scenario, whitened: bool = False) -> Callable:
    """Pure ``update(xhat, P, y, B, h2) -> (u, xhat_next, P_next, info)``.

    `y`: readings ỹ (K,) (NaN/inf = no reading), or with `whitened` the
    whitened innovation √π (ỹ − C x̂). info: throughput D (bits), precision π
    (as used: 0 where the reading was missing), posterior x̂_t, P_t and
    expected_cost tr(M P_t).
    """
    s = scenario

    def update(xhat: Array, P: Array, y: Array, B: Array, h2: Array):
        state = _twin_state(xhat, P, h2)
        D, pi = env.link_precision(B, state, s)
        y = jnp.asarray(y, xhat.dtype)
        valid = jnp.isfinite(y) & (pi > 0)
        pi = jnp.where(valid, pi, 0.0)
        if whitened:
            innovation_w = jnp.where(valid, y, 0.0)
        else:
            innovation_w = jnp.where(
                valid, jnp.sqrt(pi) * (jnp.where(valid, y, 0.0) - s.C @ xhat), 0.0
            )
        x_post, P_post = control.kalman_update(xhat, P, s.C, pi, innovation_w)
        u = -s.G @ x_post
        xhat_next, P_next = control.kalman_predict(x_post, P_post, u, s.Phi, s.Gamma, s.V)
        info = {
            "throughput": D,
            "precision": pi,
            "x_post": x_post,
            "P_post": P_post,
            "expected_cost": jnp.trace(s.M @ P_post),
        }
        return u, xhat_next, P_next, info

    return update


@jax.jit
def update_fn(scenario, xhat, P, y, B, h2):
    """Jitted `make_update` on readings ỹ: (u, xhat_next, P_next, info)."""
    return make_update(scenario)(xhat, P, y, B, h2)


def make_cycle(
    actor: Callable[[env.Observation], Array],
    scenario: Scenario,
    action_map: Callable[[Array, Array], Array] = action_to_bandwidth,
) -> Callable:
    """Pure ``cycle(xhat, P, y, B, h2, h2_next) -> (u, xhat_next, P_next, B_next, info)``:
    `make_update` of this cycle, then `make_allocate` of the next on the new prior."""
    update, allocate = make_update(scenario), make_allocate(actor, scenario, action_map)

    def cycle(xhat: Array, P: Array, y: Array, B: Array, h2: Array, h2_next: Array):
        u, xhat_next, P_next, info = update(xhat, P, y, B, h2)
        return u, xhat_next, P_next, allocate(xhat_next, P_next, h2_next), info

    return cycle


_INFO_KEYS = ("throughput", "precision", "x_post", "P_post", "expected_cost")


def _packed_info(fn: Callable) -> Callable:
    """`fn` with its last result (the info dict) flattened into one vector (one transfer)."""

    def packed(*args):
        *out, info = fn(*args)
        return (*out, jnp.concatenate([jnp.ravel(info[k]) for k in _INFO_KEYS]))

    return packed


def _unpack_info(flat: np.ndarray, num_sensors: int, num_states: int) -> dict[str, np.ndarray]:
    K, n = num_sensors, num_states
    sizes = {"throughput": (K,), "precision": (K,), "x_post": (n,), "P_post": (n, n),
             "expected_cost": ()}  # fmt: skip
    info, start = {}, 0
    for k in _INFO_KEYS:
        size = int(np.prod(sizes[k]))
        info[k] = flat[start : start + size].reshape(sizes[k])
        start += size
    return info


class OnlineAllocator:
    """The hub's online loop: actor + digital twin (paper §III-E); see the module docstring.

    ``OnlineAllocator(state, config, scenario)`` with a single agent's train state of any
    registered agent (PPO, SAC, TD3; its observation statistics included), or
    ``OnlineAllocator.from_checkpoint(path, seed_index=0)``.

    The twin starts at the reset prior x̂ = 0, P = P1 (`reset`, or
    `reset(xhat, P)` for another prior). Inputs are array-likes; outputs are
    NumPy arrays in the scenario's dtype.
    """

    def __init__(self, state: Any, config: Any, scenario: Scenario) -> None:
        if agents.num_agents(state):
            raise ValueError("OnlineAllocator: batched train state; pick one agent (seed_index)")
        spec = agents.spec_of(config)
        self.config, self.scenario = config, scenario
        self.policy_params = spec.policy_params(state)
        actor = agents.make_actor(state, config, scenario)
        action_map = agents.action_map_of(config)
        self._allocate = jax.jit(make_allocate(actor, scenario, action_map))
        self._update = jax.jit(_packed_info(make_update(scenario)))
        self._update_whitened = jax.jit(_packed_info(make_update(scenario, whitened=True)))
        self._cycle = jax.jit(_packed_info(make_cycle(actor, scenario, action_map)))

        self._dtype = scenario.P1.dtype
        self._np_dtype = np.dtype(self._dtype)
        self.reset()

    @classmethod
    def from_checkpoint(cls, path: str | Path, seed_index: int = 0) -> OnlineAllocator:
        """From a `checkpoint.save` directory; `seed_index` picks one agent of a seed batch."""
        state, config, scenario = checkpoint.load(path)
        if agents.num_agents(state):
            state = agents.select_agent(state, seed_index)
        elif seed_index != 0:
            raise ValueError(f"from_checkpoint: {path} holds one agent, seed_index={seed_index}")
        return cls(state, config, scenario)

    # ------------------------------------------------------------------ twin
    def reset(self, xhat: Any = None, P: Any = None) -> None:
        """Set the twin's prior (default x̂_{1|0} = 0, P_{1|0} = P1, as `env.reset`) and clear
        `info`."""
        s = self.scenario
        self._info_flat: Array | None = None
        self.xhat = (
            jnp.zeros((s.num_states,), self._dtype)
            if xhat is None
            else jnp.asarray(xhat, self._dtype)
        )
        self.P = s.P1 if P is None else jnp.asarray(P, self._dtype)

    @property
    def twin(self) -> tuple[np.ndarray, np.ndarray]:
        """The current prior (x̂_{t|t-1}, P_{t|t-1}) as NumPy arrays."""
        return np.asarray(self.xhat), np.asarray(self.P)

    # ------------------------------------------------------------------ cycle
    def _h(self, x: Any) -> np.ndarray:
        # np.asarray, not jnp.asarray: a NumPy argument goes to the compiled call directly,
        # while jnp.asarray costs ~90 µs of Python per array on CPU.
        return np.asarray(x, self._np_dtype)

    @property
    def info(self) -> dict[str, np.ndarray]:
        """The last update's throughput D (bits), precision π (0 where no reading), posterior
        x̂_t, P_t and expected_cost tr(M P_t), as NumPy arrays ({} before any update)."""
        if self._info_flat is None:
            return {}
        s = self.scenario
        return _unpack_info(np.asarray(self._info_flat), s.num_sensors, s.num_states)

    def allocate(self, h2: Any) -> np.ndarray:
        """Bandwidths B (K,) in Hz for this cycle's channel |h|² (K,)."""
        return np.asarray(self._allocate(self.xhat, self.P, self._h(h2)))

    def update(self, y: Any, B: Any, h2: Any) -> np.ndarray:
        """Readings ỹ (K,) (NaN = none) received with bandwidths B on channel h2 -> u (m,).

        Advances the twin to the next prior."""
        args = (self._h(y), self._h(B), self._h(h2))
        u, self.xhat, self.P, self._info_flat = self._update(self.xhat, self.P, *args)
        return np.asarray(u)

    def update_whitened(self, innovation_w: Any, B: Any, h2: Any) -> np.ndarray:
        """`update` from the whitened innovation √π (ỹ − C x̂) (K,) instead of ỹ."""
        args = (self._h(innovation_w), self._h(B), self._h(h2))
        u, self.xhat, self.P, self._info_flat = self._update_whitened(self.xhat, self.P, *args)
        return np.asarray(u)

    def cycle(self, y: Any, B: Any, h2: Any, h2_next: Any) -> tuple[np.ndarray, np.ndarray]:
        """`update(y, B, h2)` then `allocate(h2_next)` in one compiled call -> (u, B_next)."""
        args = (self._h(y), self._h(B), self._h(h2), self._h(h2_next))
        u, self.xhat, self.P, B_next, self._info_flat = self._cycle(self.xhat, self.P, *args)
        return np.asarray(u), np.asarray(B_next)
