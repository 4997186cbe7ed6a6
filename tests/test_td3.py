"""TD3 (sc3jax.agents.td3, model §6): learning on a tiny budget, the delayed actor updates,
vmap = separate runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import agents
from sc3jax.agents import td3
from sc3jax.evaluation import evaluate
from sc3jax.loop import env, wrappers
from sc3jax.loop import scenario as sc

#: A tiny learning run (reward "expected", scale 0.1, the figure's option).
LEARN = agents.TD3Config(total_steps=2000, log_every=500, reward="expected", reward_scale=0.1)
#: vmap-vs-separate runs: short, small batch, training starts early, two environments.
SHORT = agents.TD3Config(
    total_steps=120, log_every=40, learning_starts=20, batch_size=32, num_envs=2
)
#: The default suite's run: 200 steps, 150 gradient steps on minibatches of 32.
TINY = agents.TD3Config(total_steps=200, log_every=100, learning_starts=50, batch_size=32)


@pytest.fixture(scope="module")
def small_scenario():
    return sc.paper_scenario(B_max=40e3, horizon=20)


def _random_scheme(key, state, scenario):
    a = jax.random.uniform(key, (scenario.num_sensors,), minval=-1.0, maxval=1.0)
    return wrappers.action_to_bandwidth(a, scenario.B_max)


def test_trains_and_acts(small_scenario):
    """A tiny run: metrics per logging cycle, finite losses once training started, the
    gradient-step count, a full buffer; the deterministic actor is a valid allocation."""
    config = TINY
    state, metrics = agents.train(jax.random.key(0), small_scenario, config)
    assert metrics["cost"].shape == (config.num_cycles,)
    np.testing.assert_array_equal(np.asarray(metrics["env_steps"]), [100, 200])
    # every cycle has actor updates (every policy_delay-th step): the skipped steps' NaN
    # losses are dropped from the cycle mean
    for k, v in metrics.items():
        assert np.all(np.isfinite(np.asarray(v))), k
    assert set(td3.TD3.loss_names) <= set(metrics)
    assert int(state.learner.grad_step) == config.total_steps - config.learning_starts
    assert int(state.buffer.size) == config.capacity == 200
    # the deterministic actor is a valid allocation
    scheme = agents.agent_scheme(state, config)
    s0, obs = jax.jit(env.reset)(jax.random.key(1), small_scenario)
    B = jax.jit(scheme)(jax.random.key(2), s0, small_scenario)
    assert B.shape == (small_scenario.num_sensors,)
    np.testing.assert_allclose(float(jnp.sum(B)), float(small_scenario.B_max), rtol=1e-5)
    want = td3.actor_action(state.learner.actor_params, obs, config, 4)
    np.testing.assert_allclose(agents.make_actor(state, config)(obs), want, rtol=1e-6)
    # the target actor trails the actor (Polyak averaging every policy_delay-th step)
    leaves = zip(jax.tree.leaves(state.learner.actor_params),
                 jax.tree.leaves(state.learner.target_actor_params), strict=True)  # fmt: skip
    assert any(not np.allclose(a, t) for a, t in leaves)


@pytest.mark.slow  # ~1-2 min: 2000 steps with a gradient step each, two evaluations
def test_learns_better_than_random(small_scenario):
    config = LEARN
    state, metrics = agents.train(jax.random.key(0), small_scenario, config)
    np.testing.assert_array_equal(np.asarray(metrics["env_steps"]), [500, 1000, 1500, 2000])
    for k, v in metrics.items():
        assert np.all(np.isfinite(np.asarray(v))), k
    key = jax.random.key(123)
    agent = evaluate(small_scenario, agents.as_scheme(state, config, "td3"), key, 200)
    rand = evaluate(small_scenario, _random_scheme, key, 200, name="random")
    assert agent.scheme == "td3"
    assert np.isfinite(agent.cost_mean)
    assert agent.cost_mean < rand.cost_mean, (agent.cost_mean, rand.cost_mean)


@pytest.mark.slow  # ~30 s: two programs to compile (batched and unbatched)
def test_vmap_equals_separate_runs(small_scenario):
    config = SHORT
    keys = jax.random.split(jax.random.key(5), 2)
    fast = agents.FAST_COMPILE  # ~half the compile time; these runs are short
    states, metrics = agents.train_many(keys, small_scenario, config, fast)
    assert agents.num_agents(states) == 2
    for i in range(2):
        s, m = agents.train(keys[i], small_scenario, config, fast)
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
