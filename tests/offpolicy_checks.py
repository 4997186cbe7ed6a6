"""Checks shared by the SAC and TD3 tests (one body, two agents)."""

import dataclasses

import chex
import jax
import numpy as np

from sc3jax import agents, devices
from sc3jax.agents import core
from sc3jax.evaluation import evaluate
from sc3jax.loop import wrappers


def random_scheme(key, state, scenario):
    """Uniform random actions through the allocation map (the floor a learner must beat)."""
    a = jax.random.uniform(key, (scenario.num_sensors,), minval=-1.0, maxval=1.0)
    return wrappers.action_to_bandwidth(a, scenario.B_max)


def check_learns_better_than_random(scenario, config, name):
    """Finite metrics at the logged steps, and the trained agent beats random actions."""
    state, metrics = agents.train(jax.random.key(0), scenario, config)
    np.testing.assert_array_equal(np.asarray(metrics["env_steps"]), [500, 1000, 1500, 2000])
    for k, v in metrics.items():
        assert np.all(np.isfinite(np.asarray(v))), k
    key = jax.random.key(123)
    agent = evaluate(scenario, agents.as_scheme(state, config, name), key, 200)
    rand = evaluate(scenario, random_scheme, key, 200, name="random")
    assert agent.scheme == name
    assert np.isfinite(agent.cost_mean)
    assert agent.cost_mean < rand.cost_mean, (agent.cost_mean, rand.cost_mean)


def check_vmap_equals_separate_runs(scenario, config):
    """Two seeds trained at once equal the two single runs (metrics and actor parameters)."""
    keys = jax.random.split(jax.random.key(5), 2)
    fast = agents.FAST_COMPILE  # ~half the compile time; these runs are short
    states, metrics = agents.train_many(keys, scenario, config, fast)
    assert agents.num_agents(states) == 2
    for i in range(2):
        s, m = agents.train(keys[i], scenario, config, fast)
        for k in m:
            np.testing.assert_allclose(
                np.asarray(metrics[k][i]), np.asarray(m[k]), rtol=2e-4, atol=2e-5, err_msg=k
            )
        a = jax.tree.leaves(agents.select_agent(states, i).learner.actor_params)
        for x, y in zip(a, jax.tree.leaves(s.learner.actor_params), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=2e-5)
    assert np.all(np.isfinite(np.asarray(metrics["cost"])))
    assert np.all(np.isfinite(np.asarray(metrics["critic_loss"])))
    assert int(states.buffer.size[0]) == config.capacity == 120


def check_traced_hyperparameters_equal_single_runs(scenario, config, values):
    """`train_many` over 2 seeds with traced `values` ({field: 2 values}): one compiled
    program (also for a second grid of other values), each agent equal to its single run
    with those values in the config, and the two agents differ."""
    keys = jax.random.split(jax.random.key(7), 2)
    fast = agents.FAST_COMPILE
    states, metrics = agents.train_many(keys, scenario, config, fast, values)
    spec = agents.spec_of(config)
    defaults = {f.name: f.default for f in dataclasses.fields(config) if f.name in values}
    base = dataclasses.replace(config, **defaults)
    program = core.compiled_train(spec.make_train, base, True, core.options_key(fast),
                                  tuple(sorted(values)), devices.batch_mesh())  # fmt: skip
    assert program._cache_size() == 1
    agents.train_many(keys, scenario, config, fast, {k: v[::-1] for k, v in values.items()})
    assert program._cache_size() == 1  # other values, the same program
    for i in range(2):
        single = dataclasses.replace(config, **{k: float(v[i]) for k, v in values.items()})
        state, single_metrics = agents.train(keys[i], scenario, single, fast)
        for k in single_metrics:
            np.testing.assert_allclose(np.asarray(metrics[k][i]), np.asarray(single_metrics[k]),
                                       rtol=2e-4, atol=2e-5, err_msg=f"{k} {i}")  # fmt: skip
        # parameters: float32 summation order differs between the batched and the single
        # program, and the drift grows over the run (3.0e-5 measured on jax 0.10.2 for TD3);
        # the agent of the other values differs by far more (checked), so this still tells
        # the two settings apart
        mine = agents.select_agent(states, i).learner.actor_params
        chex.assert_trees_all_close(mine, state.learner.actor_params, rtol=2e-4, atol=1e-4)
        other = agents.select_agent(states, 1 - i).learner.actor_params
        gap = max(
            float(np.max(np.abs(a - b)))
            for a, b in zip(
                jax.tree.leaves(other), jax.tree.leaves(state.learner.actor_params), strict=True
            )
        )
        assert gap > 10 * 1e-4, gap
    assert not np.allclose(metrics["critic_loss"][0], metrics["critic_loss"][1])
