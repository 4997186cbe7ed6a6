"""SAC (sc3jax.agents.sac, model §6): learning on a tiny budget, the deterministic actor as
a scheme, vmap = separate runs."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import offpolicy_checks
import pytest

from sc3jax import agents
from sc3jax.agents import offpolicy, sac
from sc3jax.agents.distributions import squashed_sample
from sc3jax.loop import env
from sc3jax.loop import scenario as sc

#: A tiny learning run (reward "expected", scale 0.1, the figure's option), starting at
#: α = 0.1 (SB3 "auto_0.1"): from α = 1 the entropy bonus dominates the ≈ −1 rewards for
#: longer than this budget.
LEARN = agents.SACConfig(
    total_steps=2000, log_every=500, reward="expected", reward_scale=0.1, ent_coef_init=0.1
)
#: vmap-vs-separate runs: short, small batch, training starts early.
SHORT = agents.SACConfig(total_steps=120, log_every=40, learning_starts=20, batch_size=32)
#: The default suite's run: 200 steps, 150 gradient steps on minibatches of 32.
TINY = agents.SACConfig(total_steps=200, log_every=100, learning_starts=50, batch_size=32)


@pytest.fixture(scope="module")
def small_scenario():
    return sc.paper_scenario(B_max=40e3, horizon=20)


@pytest.mark.slow  # ~20 s: the trainer's program (one SAC update alone: the test below)
def test_trains_and_acts(small_scenario):
    """A tiny run: metrics per logging cycle, finite losses once training started, the
    gradient-step count, a full buffer; the deterministic actor is a valid allocation."""
    config = TINY
    state, metrics = agents.train(jax.random.key(0), small_scenario, config, agents.FAST_COMPILE)
    assert metrics["cost"].shape == (config.num_cycles,)
    np.testing.assert_array_equal(np.asarray(metrics["env_steps"]), [100, 200])
    for k, v in metrics.items():
        assert np.all(np.isfinite(np.asarray(v))), k
    assert set(sac.SAC.loss_names) <= set(metrics)
    assert int(state.learner.grad_step) == config.total_steps - config.learning_starts
    assert int(state.buffer.size) == config.capacity == 200
    # the deterministic actor tanh(μ(o)) is a valid allocation
    scheme = agents.agent_scheme(state, config)
    s0, obs = jax.jit(env.reset)(jax.random.key(1), small_scenario)
    B = jax.jit(scheme)(jax.random.key(2), s0, small_scenario)
    assert B.shape == (small_scenario.num_sensors,)
    np.testing.assert_allclose(float(jnp.sum(B)), float(small_scenario.B_max), rtol=1e-5)
    mean, _ = sac.actor_distribution(state.learner.actor_params, obs, config, 4)
    np.testing.assert_allclose(agents.make_actor(state, config)(obs), jnp.tanh(mean), rtol=1e-6)


def _transitions(scenario, key, size):
    """`size` transitions between reset observations, random actions and rewards."""
    k_obs, k_next, k_action, k_reward = jax.random.split(key, 4)
    reset = jax.vmap(env.reset, (0, None))
    obs = reset(jax.random.split(k_obs, size), scenario)[1]
    next_obs = reset(jax.random.split(k_next, size), scenario)[1]
    K = scenario.num_sensors
    return offpolicy.Buffer(
        obs=obs,
        action=jax.random.uniform(k_action, (size, K), minval=-1.0, maxval=1.0),
        reward=-jax.random.uniform(k_reward, (size,)),
        next_obs=next_obs,
        terminated=jnp.zeros((size,)),
        ptr=jnp.zeros((), jnp.int32),
        size=jnp.asarray(size, jnp.int32),
    )


def test_one_update_moves_the_targets_by_tau_and_log_alpha_by_adams_first_step(small_scenario):
    """One SAC gradient step (the trainer's inner step): finite losses; the target critics
    move to (1 − τ)·target + τ·critic; log α moves by Adam's first step, ≈ lr, in the
    direction of mean(log π − target entropy) of the batch (SB3's entropy loss)."""
    config = TINY
    K = small_scenario.num_sensors
    # the learner alone, op by op: compiling its 27 orthogonal kernels' initialisation, or
    # resetting environments op by op, costs seconds
    dummy = offpolicy.dummy_observation(env.observation_sizes(small_scenario), jnp.float32)
    learner = sac.init_learner(jax.random.key(0), jax.random.key(1), dummy, K, jnp.float32,
                               config)  # fmt: skip
    batch = jax.jit(_transitions, static_argnums=2)(small_scenario, jax.random.key(3),
                                                    config.batch_size)  # fmt: skip
    key = jax.random.key(2)
    new, metrics = jax.jit(sac.update, static_argnums=3)(learner, batch, key, config)
    assert int(new.grad_step) == 1
    for name, value in metrics.items():
        assert np.isfinite(float(value)), name
    want = jax.tree.map(lambda t, c: (1 - config.tau) * t + config.tau * c,
                        learner.target_critic_params, new.critic_params)  # fmt: skip
    chex.assert_trees_all_close(new.target_critic_params, want, rtol=1e-6, atol=1e-7)
    assert not np.allclose(np.asarray(jax.tree.leaves(new.actor_params)[0]),
                           np.asarray(jax.tree.leaves(learner.actor_params)[0]))  # fmt: skip
    # the log π of the entropy step: the same draw as `sac.update`'s
    mean, log_std = sac.actor_distribution(learner.actor_params, batch.obs, config, K)
    k_pi = jax.random.split(key)[0]
    _, log_pi = squashed_sample(mean, log_std, jax.random.normal(k_pi, mean.shape))
    error = float(jnp.mean(log_pi)) - K  # target entropy "auto" = −K
    step = float(new.log_alpha - learner.log_alpha)
    np.testing.assert_allclose(abs(step), config.learning_rate, rtol=1e-3)
    assert np.sign(step) == np.sign(error)


@pytest.mark.slow  # ~1-2 min: 2000 steps with a gradient step each, two evaluations
def test_learns_better_than_random(small_scenario):
    offpolicy_checks.check_learns_better_than_random(small_scenario, LEARN, "sac")


@pytest.mark.slow  # ~30 s: two programs to compile (batched and unbatched)
def test_vmap_equals_separate_runs(small_scenario):
    offpolicy_checks.check_vmap_equals_separate_runs(small_scenario, SHORT)
