"""PPO configuration and presets (model §4)."""

from __future__ import annotations

import dataclasses
from typing import Any

from sc3jax.agents import networks
from sc3jax.agents.core import ConfigChecker
from sc3jax.loop.reward import REWARDS
from sc3jax.loop.wrappers import ACTION_MAPS

#: Action types (`PPOConfig.action`, model §1.2): "allocation" — a diagonal Gaussian
#: a ∈ R^K mapped to bandwidths by the paper's eq. B_k (model §3.6 `drl`); "scheduling" —
#: K Bernoulli actions (which sensors transmit), active sensors split B_max equally (§3.7).
ACTIONS = tuple(ACTION_MAPS)

#: Named configurations: "paper" is model §4 as the paper states it; "tuned" adds the
#: training-signal options that measured best at 50 kHz (expected-cost reward, reward
#: scale 0.1, observation normalisation; experiments/ppo_quality.py, README "Results").
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "tuned": {"reward": "expected", "reward_scale": 0.1, "normalize_obs": True},
    # the sensor-token network (model §6.4, any K): tuned's reward, no normalisation
    "tokens": {"reward": "expected", "reward_scale": 0.1, "network": "tokens"},
}
#: The float fields that `train_many` can trace (one compilation for a grid of values):
#: each enters only arithmetic (losses, GAE, optimiser, reward), never Python control flow.
TRACEABLE = ("learning_rate", "clip", "ent_coef", "vf_coef", "gamma", "gae_lambda",
             "reward_scale", "max_grad_norm")  # fmt: skip
#: The preset `sc3jax train`, `sc3jax sweep` and `make run` use unless told otherwise.
DEFAULT_PRESET = "tuned"


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (model §4: paper Table II, SB3 defaults elsewhere).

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
    progress_every: int = 0  # host progress line every N updates (0: silent), core.report_progress
    action: str = "allocation"  # ACTIONS

    def __post_init__(self) -> None:
        check = ConfigChecker(self)
        check.ints(
            ("total_steps", "num_envs", "num_steps", "minibatch_size", "epochs", "hidden"), 1
        )
        check.ints(("progress_every",), 0)
        check.bools(("anneal_lr", "normalize_advantages", "normalize_obs"))
        check.positive(
            ("learning_rate", "clip", "max_grad_norm", "adam_eps", "reward_scale", "obs_clip")
        )
        check.non_negative(("ent_coef", "vf_coef"))
        check.interval("gamma", 0.0, 1.0, closed_low=False)
        check.interval("gae_lambda", 0.0, 1.0, closed_low=True)
        check.choice("network", networks.NETWORKS)
        check.unnormalised_tokens()
        check.choice("reward", REWARDS)
        check.choice("action", ACTIONS)
        check.require(
            self.total_steps >= self.batch_size,
            "total_steps",
            f"must be >= num_envs * num_steps = {self.batch_size}",
        )
        check.require(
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
