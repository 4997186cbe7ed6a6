"""Hyperparameter search (sc3jax.evaluation.tuning): the space is checked first, and every
trial's cost is its own agents' evaluation (slow: trains 2 batches of 2 trials)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from sc3jax import agents
from sc3jax.agents import core, ppo
from sc3jax.evaluation import evaluate, tuning
from sc3jax.loop import scenario as sc

TINY = ppo.PPOConfig(total_steps=256, num_envs=4, num_steps=32, minibatch_size=64, epochs=1)


@pytest.mark.parametrize(
    "space, match",
    [({"hidden": (8, 64, False)}, "traceable"), ({"clip": (0.3, 0.1, False)}, "low < high"),
     ({"learning_rate": (0.0, 1e-3, True)}, "log"), ({"gamma": (0.5, 1.5, False)}, "gamma")],
)  # fmt: skip
def test_space_is_checked_first(space, match):
    with pytest.raises(ValueError, match=match):
        tuning.check_space(TINY, space)
    tuning.check_space(ppo.PPOConfig(), tuning.PPO_SPACE)


@pytest.mark.slow
def test_tune_trials_are_their_agents_evaluations():
    pytest.importorskip("optuna")
    s = sc.paper_scenario(B_max=40e3, horizon=20)
    space = {"learning_rate": (1e-4, 1e-2, True), "clip": (0.1, 0.3, False)}
    seen = []
    result = tuning.tune(s, TINY, space, batches=2, batch_size=2, seeds=1, episodes=8, seed=3,
                         eval_seed=4, on_batch=lambda step, done: seen.append(step))  # fmt: skip
    assert seen == [0, 1] and len(result.trials) == 4
    assert len({t["params"]["learning_rate"] for t in result.trials}) == 4
    assert result.study.best_trial.number == result.best["number"]
    trial = result.trials[2]
    config = dataclasses.replace(TINY, **trial["params"])
    state, _ = agents.train(jax.random.split(jax.random.key(3), 1)[0], s, config,
                            core.FAST_COMPILE)  # fmt: skip
    alone = evaluate(s, agents.as_scheme(state, config), jax.random.PRNGKey(4), episodes=8)
    np.testing.assert_allclose(trial["cost"], alone.cost_mean, rtol=2e-3)
