"""PPO, the paper's agent (model §4): config, losses and the trainer, registered as "ppo"."""

from sc3jax.agents.ppo.config import ACTIONS, DEFAULT_PRESET, PRESETS, TRACEABLE, PPOConfig
from sc3jax.agents.ppo.losses import compute_gae, make_optimizer, ppo_loss
from sc3jax.agents.ppo.train import (
    TrainState,
    Transition,
    collect_rollout,
    init_state,
    make_step,
    make_train,
    policy_action,
    update_step,
)
from sc3jax.agents.registry import AgentSpec, register_agent


def _policy_params(state: TrainState):
    """(network params, observation statistics) — what `policy_action` needs."""
    return state.params, state.obs_stats


def _policy_action(policy_params, obs, config: PPOConfig, scenario=None):
    params, obs_stats = policy_params
    return policy_action(params, obs, config, obs_stats, scenario)


AGENT = register_agent(
    AgentSpec(
        name="ppo",
        config_type=PPOConfig,
        presets=PRESETS,
        make_train=make_train,
        init_state=init_state,
        make_step=make_step,
        num_records=lambda config: config.num_updates,
        policy_params=_policy_params,
        policy_action=_policy_action,
        action_type=lambda config: config.action,
        traceable=TRACEABLE,
        default_preset=DEFAULT_PRESET,
        reads_scenario=lambda config: config.network == "tokens",
    )
)

__all__ = [
    "ACTIONS",
    "DEFAULT_PRESET",
    "PRESETS",
    "AGENT",
    "PPOConfig",
    "TRACEABLE",
    "TrainState",
    "Transition",
    "collect_rollout",
    "compute_gae",
    "init_state",
    "make_optimizer",
    "make_step",
    "make_train",
    "policy_action",
    "ppo_loss",
    "update_step",
]
