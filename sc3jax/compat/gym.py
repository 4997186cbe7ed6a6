"""A Gymnasium view of the pure JAX SC3 environment, for PyTorch / SB3 users.

`SC3GymEnv(scenario)` is a ``gymnasium.Env`` with NumPy in and out over
`env.reset` / `wrappers.step` (the allocation action map over `env.step_bandwidth`):

- action: ``Box(-1, 1, (K,), float32)``, mapped to bandwidths by the paper's
  eq. B_k (`wrappers.action_to_bandwidth`);
- observation (``observation="flat"``, default): a float32 ``Box`` of shape
  (K + n + n(n+1)/2,), the groups of `env.Observation` concatenated in the order
  ``[channel (K) | xhat (n) | cov (n(n+1)/2)]`` (channel: equal-share SNR in
  dB / 20; xhat: x̂_{t|t-1}; cov: sign(P) log(1+|P|) of the row-major upper
  triangle of P_{t|t-1}); `split_observation` cuts it back into groups.
  Bounds: the channel group is ≥ −5 (the −100 dB floor), every entry lies in
  ±float32 max (finite bounds, so `check_env` has nothing to warn about;
  values are clipped to them, which only matters for a diverged loop).
  With ``observation="dict"`` a ``Dict`` space with keys channel, xhat, cov.
- reward −c_t; ``terminated`` by the early-termination rule, ``truncated`` at
  the horizon; info: state_cost, input_cost, throughput (K,), bandwidth (K,),
  expected_cost tr(M P_t) (NumPy).
- ``reset(seed=...)`` seeds ``self.np_random`` (Gymnasium's rule); the JAX key
  of the episode is drawn from it, and every step's key from that, so a
  seeded reset gives a reproducible episode for the same actions.

Typical use with PyTorch::

    import gymnasium as gym, torch
    from sc3jax import paper_scenario
    from sc3jax.compat.gym import SC3GymEnv

    env = SC3GymEnv(paper_scenario())
    obs, info = env.reset(seed=0)
    policy = torch.nn.Sequential(torch.nn.Linear(obs.size, 64), torch.nn.Tanh(),
                                 torch.nn.Linear(64, env.action_space.shape[0]))
    while True:
        with torch.no_grad():
            a = policy(torch.as_tensor(obs)).clamp(-1, 1).numpy()
        obs, reward, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            break

or ``gymnasium.make(ENV_ID, scenario=scenario)`` (ENV_ID = "sc3jax/SC3-v0", registered on
import), or ``stable_baselines3.PPO("MlpPolicy", SC3GymEnv(scenario))``; wrap it in
``gymnasium.vector.SyncVectorEnv`` for several copies. JAX runs on its default
device (CPU is fastest for one small env; set ``JAX_PLATFORMS=cpu``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from sc3jax.loop import env
from sc3jax.loop.scenario import Scenario
from sc3jax.loop.wrappers import step as allocation_step

INFO_KEYS = ("state_cost", "input_cost", "throughput", "bandwidth", "expected_cost")
OBSERVATIONS = ("flat", "dict")
#: Registered id: ``gymnasium.make(ENV_ID, scenario=...)``.
ENV_ID = "sc3jax/SC3-v0"
_BIG = float(np.finfo(np.float32).max)
#: The channel group's floor: SNR floored at −100 dB, /20 (`env.observe`).
CHANNEL_FLOOR = -5.0


@jax.jit
def _reset(key: jax.Array, scenario: Scenario):
    k_episode, k_reset = jax.random.split(key)
    state, obs = env.reset(k_reset, scenario)
    return k_episode, state, obs


@jax.jit
def _step(key: jax.Array, state: env.EnvState, action: jax.Array, scenario: Scenario):
    key, k_step = jax.random.split(key)
    state, obs, reward, _, info = allocation_step(k_step, state, action, scenario)
    return key, state, obs, reward, info


class SC3GymEnv(gym.Env):
    """Gymnasium environment over `sc3jax.loop.env` (see the module docstring)."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        scenario: Scenario,
        seed: int | None = None,
        observation: str = "flat",
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"SC3GymEnv: render_mode must be None, got {render_mode!r}")
        if observation not in OBSERVATIONS:
            raise ValueError(f"SC3GymEnv: observation must be one of {OBSERVATIONS}")
        self.render_mode = None
        self.scenario = scenario
        self.observation = observation
        self.sizes = env.observation_sizes(scenario)
        K = scenario.num_sensors
        self.action_space = gym.spaces.Box(-1.0, 1.0, (K,), np.float32)
        floors = (CHANNEL_FLOOR, -_BIG, -_BIG)
        lows = [np.full(s, lo, np.float32) for s, lo in zip(self.sizes, floors, strict=True)]
        self._lows = lows
        if observation == "flat":
            low = np.concatenate(lows)
            self.observation_space = gym.spaces.Box(low, np.full_like(low, _BIG), dtype=np.float32)
        else:
            self.observation_space = gym.spaces.Dict(
                {
                    g: gym.spaces.Box(lo, np.full_like(lo, _BIG), dtype=np.float32)
                    for g, lo in zip(env.Observation._fields, lows, strict=True)
                }
            )
        self._seed = seed
        self._dtype = scenario.P1.dtype

        self._key = None
        self._state = None

    def split_observation(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cut a flat observation (..., K + n + n(n+1)/2) into (channel, xhat, cov)."""
        K, n, _ = self.sizes
        return obs[..., :K], obs[..., K : K + n], obs[..., K + n :]

    def _obs(self, obs: env.Observation) -> Any:
        groups = [
            np.clip(np.asarray(x, np.float32), lo, _BIG)
            for x, lo in zip(obs, self._lows, strict=True)
        ]
        if self.observation == "flat":
            return np.concatenate(groups)
        return dict(zip(env.Observation._fields, groups, strict=True))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None and self._seed is not None and self._key is None:
            seed = self._seed
        super().reset(seed=seed)
        data = self.np_random.integers(0, 2**32, size=2, dtype=np.uint32)
        key = jax.random.wrap_key_data(jnp.asarray(data), impl="threefry2x32")
        self._key, self._state, obs = _reset(key, self.scenario)
        return self._obs(obs), {}

    def _checked_action(self, action: Any) -> np.ndarray:
        """The action as float64 of the action space's shape; a ValueError for another
        shape (no silent reshape), a non-numeric or a non-finite action."""
        try:
            arr = np.asarray(action, np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"SC3GymEnv.step: action must be numeric, got {action!r}") from err
        shape = self.action_space.shape
        if arr.shape != shape:
            raise ValueError(f"SC3GymEnv.step: action must have shape {shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"SC3GymEnv.step: action must be finite, got {arr.tolist()}")
        return arr

    def step(self, action: Any):
        if self._state is None:
            raise RuntimeError("SC3GymEnv: call reset() before step()")
        a = jnp.asarray(self._checked_action(action), self._dtype)
        self._key, self._state, obs, reward, info = _step(self._key, self._state, a, self.scenario)
        info = jax.device_get(info)
        out = {k: np.asarray(info[k]) for k in INFO_KEYS}
        out["cost"] = np.asarray(info["cost"])
        return (
            self._obs(obs),
            float(reward),
            bool(info["terminated"]),
            bool(info["truncated"]),
            out,
        )


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="sc3jax.compat.gym:SC3GymEnv")
