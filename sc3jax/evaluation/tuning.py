"""Hyperparameter search with optuna (the `tune` extra): a sequential study whose every
step trains a batch of trials as one vmapped program (model §4).

Each step asks optuna for `batch_size` trials, trains all of them × `seeds` with
`agents.train_many` (the trials' values are traced hyperparameters, so every step reuses
one compiled program), evaluates every agent's deterministic policy on the same
common-random-number episodes, and tells optuna each trial's cost averaged over its
seeds. Every trial trains from the same seed keys, so trials differ only by their
hyperparameters. The search's costs are selection-biased: judge the winner on fresh
training seeds and fresh evaluation draws (experiments/tune_ppo.py does).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

from sc3jax import agents
from sc3jax.evaluation.evaluate import evaluate
from sc3jax.loop.scenario import Scenario

#: PPO's default search space: name -> (low, high, log scale).
PPO_SPACE: dict[str, tuple[float, float, bool]] = {
    "learning_rate": (3e-5, 3e-3, True),
    "clip": (0.1, 0.3, False),
    "ent_coef": (0.0, 0.01, False),
    "vf_coef": (0.25, 1.0, False),
    "gae_lambda": (0.8, 1.0, False),
    "reward_scale": (0.03, 1.0, True),
}


@dataclasses.dataclass
class TuneResult:
    """The study, and one dict per trial: number, params, cost (mean over seeds; NaN for
    a trial whose agents did not all give a finite cost) and cost_seeds."""

    study: Any
    trials: list[dict[str, Any]]

    @property
    def best(self) -> dict[str, Any]:
        finite = [t for t in self.trials if np.isfinite(t["cost"])]
        if not finite:
            raise ValueError("tune: no trial gave a finite cost")
        return min(finite, key=lambda t: t["cost"])


def check_space(config: Any, space: Mapping[str, tuple[float, float, bool]]) -> None:
    """Every name a traceable setting of the config's agent, low < high (> 0 on a log
    scale), and both ends values the config accepts; else a ValueError naming it."""
    spec = agents.spec_of(config)
    for name, (low, high, log) in space.items():
        if name not in spec.traceable:
            raise ValueError(f"space: {name!r} is not a traceable setting of agent "
                             f"{spec.name!r}; those are {list(spec.traceable)}")  # fmt: skip
        if not (np.isfinite(low) and np.isfinite(high) and low < high and (low > 0 or not log)):
            raise ValueError(f"space: {name} needs finite low < high (low > 0 on a log "
                             f"scale), got ({low}, {high}, log={log})")  # fmt: skip
        for value in (low, high):
            dataclasses.replace(config, **{name: float(value)})


def _costs(states: Any, scenario: Scenario, config: Any, key: jax.Array, episodes: int):
    """Evaluation cost of each agent of a batch (same draws for all)."""
    return np.array([evaluate(scenario, agent, key, episodes=episodes).cost_mean
                     for agent in agents.seed_schemes(states, config)])  # fmt: skip


def tune(
    scenario: Scenario,
    config: Any,
    space: Mapping[str, tuple[float, float, bool]] = PPO_SPACE,
    batches: int = 4,
    batch_size: int = 8,
    seeds: int = 1,
    episodes: int = 200,
    seed: int = 0,
    eval_seed: int = 0,
    on_batch: Callable[[int, list[dict[str, Any]]], None] | None = None,
) -> TuneResult:
    """Minimise the evaluation cost of `config`'s agent over `space` (module doc).

    Args:
      scenario: the (unbatched) scenario to train and evaluate on.
      config: the agent's config; the searched fields replace its values.
      space: name -> (low, high, log) of traceable float settings.
      batches: sequential optuna steps.
      batch_size: trials per step (one vmapped program of batch_size × seeds agents).
      seeds: training seeds per trial (the same keys for every trial).
      episodes: evaluation episodes per agent (key `eval_seed`, the same for all).
      seed: seeds optuna's TPE sampler and the training keys.
      eval_seed: the evaluation draws.
      on_batch: called with (step, that step's trial dicts) after every step.

    Returns:
      The `TuneResult`.
    """
    import optuna

    check_space(config, space)
    for flag, value in (("batches", batches), ("batch_size", batch_size), ("seeds", seeds),
                        ("episodes", episodes)):  # fmt: skip
        if not (isinstance(value, int) and value >= 1):
            raise ValueError(f"tune: {flag} must be an int >= 1, got {value!r}")
    study = optuna.create_study(direction="minimize",
                                sampler=optuna.samplers.TPESampler(seed=seed))  # fmt: skip
    seed_keys = jax.random.split(jax.random.key(seed), seeds)
    keys = seed_keys[np.tile(np.arange(seeds), batch_size)]
    eval_key = jax.random.PRNGKey(eval_seed)
    trials: list[dict[str, Any]] = []
    for step in range(batches):
        asked = [study.ask() for _ in range(batch_size)]
        params = [{n: t.suggest_float(n, lo, hi, log=log) for n, (lo, hi, log) in space.items()}
                  for t in asked]  # fmt: skip
        grid = {n: np.repeat([p[n] for p in params], seeds) for n in space}
        states, _ = agents.train_many(keys, scenario, config, hyperparameters=grid)
        costs = _costs(states, scenario, config, eval_key, episodes).reshape(batch_size, seeds)
        done = []
        for trial, p, row in zip(asked, params, costs, strict=True):
            cost = float(np.mean(row)) if np.all(np.isfinite(row)) else float("nan")
            if np.isfinite(cost):
                study.tell(trial, cost)
            else:
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
            done.append({"number": trial.number, "params": p, "cost": cost,
                         "cost_seeds": row.tolist()})  # fmt: skip
        trials += done
        if on_batch is not None:
            on_batch(step, done)
    return TuneResult(study, trials)
