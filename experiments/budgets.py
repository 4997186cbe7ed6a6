"""Training and evaluation budgets of the experiments, and the agent configs they train.

Full mode is the paper's (3 seeds × 4e5 PPO steps, 1000 evaluation episodes); quick
mode is a smoke run whose static shapes (PPO config, episodes, chunk size) are the same
for every figure script, so that in one Python process the compiled programs are reused
from script to script (experiments/reproduce.py, tests/test_experiments.py).
"""

from __future__ import annotations

from typing import Any

from sc3jax.agents import apg, ppo, sac, td3
from sc3jax.loop.scenario import Scenario

#: The budget's keys that are PPOConfig fields.
PPO_FIELDS = ("total_steps", "num_steps", "minibatch_size", "epochs")


def budget(quick: bool) -> dict[str, Any]:
    """Budgets of the figure scripts: the paper's in full mode, tiny with --quick.

    `chunk_size` 4 in full mode trains 4 points x 3 seeds = 12 agents per program, i.e.
    6 per core on 2 cores: about the cheapest per agent-update on CPU (a single agent
    per program costs more per update; README "Results" has the timings).
    """
    if quick:
        return {"total_steps": 512, "num_steps": 256, "minibatch_size": 128, "epochs": 2,
                "seeds": 1, "episodes": 16, "chunk_size": 2}  # fmt: skip
    return {"total_steps": 400_000, "num_steps": 2048, "minibatch_size": 256, "epochs": 10,
            "seeds": 3, "episodes": 1000, "chunk_size": 4}  # fmt: skip


def ppo_config(quick: bool, preset: str = "tuned", **fields: Any) -> ppo.PPOConfig:
    """The `drl` agent of the figures: PPO preset `preset` ("tuned": expected-cost reward,
    reward scale 0.1, observation normalisation on the paper's hyperparameters) with the
    budget's steps and batches, then `fields`."""
    b = budget(quick)
    return ppo.PPOConfig(**{**ppo.PRESETS[preset], **{k: b[k] for k in PPO_FIELDS}, **fields})


def apg_config(quick: bool, scenario: Scenario | None = None) -> apg.APGConfig:
    """The `apg` agent of the cost figures (model §6.3): the preset `sc3jax train` picks
    for `scenario` (`apg.measured_best_preset`; "best" without one), with 4 gradient steps
    of 8 environments × 16 cycles under --quick.

    Below `apg.MANY_SENSORS` sensors that is "best" (2e6 env steps of 32 environments;
    figures stored before it have 4e5 or 4e6 steps of 64, their JSON says); from there on
    (the K = 10 figure) "mpc_residual_floor", whose training plans with mpc in every
    cycle (README "The best learned allocator"). A grid's points share one sensor count
    (their scenarios are stacked), so one config serves the whole figure.
    """
    preset = "best" if scenario is None else apg.measured_best_preset(scenario)
    quick_shape = {"total_steps": 512, "num_envs": 8} if quick else {}
    return apg.APGConfig(**{**apg.PRESETS[preset], **quick_shape})


def algorithm_budget(quick: bool, offpolicy_steps: int | None = None) -> dict[str, Any]:
    """experiments/algorithms.py: seeds, PPO, APG and SAC/TD3 env steps, logging, episodes.

    SAC/TD3 do one gradient step per env step, so they get 1e5 steps in full mode (the
    budget at which off-policy methods are usually compared; wall times in README
    "Results"), PPO the paper's 4e5, APG (the default agent) the same 4e5, and APG
    distilled from `teacher` (mpc; greedy in quick mode) for `distill_steps` DAgger
    steps before the same 4e5.
    """
    if quick:
        return {"seeds": 1, "ppo_steps": 1024, "apg_steps": 2048, "distill_steps": 2,
                "teacher": "greedy", "offpolicy_steps": offpolicy_steps or 1000,
                "log_every": 250, "episodes": 16}  # fmt: skip
    return {"seeds": 3, "ppo_steps": 400_000, "apg_steps": 400_000, "distill_steps": 100,
            "teacher": "mpc", "offpolicy_steps": offpolicy_steps or 100_000,
            "log_every": 2000, "episodes": 1000}  # fmt: skip


def algorithm_configs(b: dict[str, Any], quick: bool) -> dict[str, Any]:
    """The PPO ("tuned"), SAC and TD3 ("tuned": the expected-cost reward, scale 0.1), APG
    (its defaults) and distilled APG configs of experiments/algorithms.py under budget `b`."""
    ppo_extra = {k: budget(True)[k] for k in PPO_FIELDS[1:]} if quick else {}
    shared = {"total_steps": b["offpolicy_steps"], "log_every": b["log_every"]}
    return {
        "ppo": ppo.PPOConfig(**ppo.PRESETS["tuned"], total_steps=b["ppo_steps"], **ppo_extra),
        # α starts at 0.1 ("auto_0.1"): with rewards ≈ −1 per cycle (scale 0.1) SB3's α = 1
        # lets the entropy bonus dominate the return for the first ~1e4 steps.
        "sac": sac.SACConfig(**shared, **sac.PRESETS["tuned"], ent_coef_init=0.1),
        "td3": td3.TD3Config(**shared, **td3.PRESETS["tuned"]),
        "apg": apg.APGConfig(total_steps=b["apg_steps"]),
        "apgd": apg.APGConfig(
            total_steps=b["apg_steps"], distill_steps=b["distill_steps"], teacher=b["teacher"]
        ),  # fmt: skip
    }
