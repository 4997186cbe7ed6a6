"""The loop (model §1–§2): scenario, channel, control, the environment step and its wrappers.

Pure, jittable JAX; no module here imports anything else of sc3jax.
"""

from sc3jax.loop import channel, control, env, reward, scenario, wrappers
from sc3jax.loop.env import EnvState, Observation, observe, reset, step_bandwidth
from sc3jax.loop.scenario import Scenario, make_scenario, paper_scenario
from sc3jax.loop.wrappers import action_to_bandwidth, schedule_to_bandwidth

__all__ = [
    "EnvState",
    "Observation",
    "Scenario",
    "action_to_bandwidth",
    "channel",
    "control",
    "env",
    "make_scenario",
    "observe",
    "paper_scenario",
    "reset",
    "reward",
    "scenario",
    "schedule_to_bandwidth",
    "step_bandwidth",
    "wrappers",
]
