"""TD3 (sc3jax.agents.td3, model §6): learning on a tiny budget, the delayed actor updates,
vmap = separate runs."""

import jax
import jax.numpy as jnp
import numpy as np
import offpolicy_checks
import pytest

from sc3jax import agents
from sc3jax.agents import td3
from sc3jax.loop import env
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


@pytest.mark.slow  # ~15 s of compilation; the off-policy core trains in test_sac's fast test
def test_trains_and_acts(small_scenario):
    """A tiny run: metrics per logging cycle, finite losses once training started, the
    gradient-step count, a full buffer; the deterministic actor is a valid allocation."""
    config = TINY
    state, metrics = agents.train(jax.random.key(0), small_scenario, config, agents.FAST_COMPILE)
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
    offpolicy_checks.check_learns_better_than_random(small_scenario, LEARN, "td3")


@pytest.mark.slow  # ~30 s: two programs to compile (batched and unbatched)
def test_vmap_equals_separate_runs(small_scenario):
    offpolicy_checks.check_vmap_equals_separate_runs(small_scenario, SHORT)
