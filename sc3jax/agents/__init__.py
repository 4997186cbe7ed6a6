"""Agents (model §4, §6): one shared core, a registry, and one module per agent.

    from sc3jax import agents
    config = agents.make_config("ppo", preset="tuned")      # or agents.PPOConfig(...)
    state, metrics = agents.train(key, scenario, config)    # any registered agent
    bound = agents.as_scheme(state, config)                 # evaluate it like a scheme

Registered agents: "ppo" (`agents.ppo`), "sac" (`agents.sac`), "td3" (`agents.td3`), "apg"
(`agents.apg`, analytic gradients through the expected-cost recursion). A
new agent is a new module that builds an `AgentSpec` and calls `register_agent`.
"""

from sc3jax.agents import apg, checkpoint, core, networks, offpolicy, ppo, sac, td3
from sc3jax.agents.apg import APGConfig
from sc3jax.agents.core import FAST_COMPILE
from sc3jax.agents.ppo import PPOConfig
from sc3jax.agents.registry import (
    AGENTS,
    DEFAULT_AGENT,
    AgentPolicy,
    AgentSpec,
    action_map_of,
    agent_scheme,
    as_scheme,
    default_agent_for,
    get_agent,
    make_actor,
    make_config,
    num_agents,
    register_agent,
    seed_schemes,
    select_agent,
    spec_of,
    train,
    train_many,
)
from sc3jax.agents.sac import SACConfig
from sc3jax.agents.td3 import TD3Config

__all__ = [
    "AGENTS",
    "APGConfig",
    "DEFAULT_AGENT",
    "FAST_COMPILE",
    "AgentPolicy",
    "AgentSpec",
    "PPOConfig",
    "SACConfig",
    "TD3Config",
    "action_map_of",
    "agent_scheme",
    "default_agent_for",
    "apg",
    "as_scheme",
    "checkpoint",
    "core",
    "get_agent",
    "make_actor",
    "make_config",
    "networks",
    "num_agents",
    "offpolicy",
    "ppo",
    "register_agent",
    "sac",
    "seed_schemes",
    "select_agent",
    "spec_of",
    "td3",
    "train",
    "train_many",
]
