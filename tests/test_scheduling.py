"""DRL transmission scheduling (model §3.7 `scheduling`, PPOConfig.action="scheduling"):
Bernoulli policy pieces, rollouts, the scheme, vmapped training and learning. The
schedule → bandwidth map is tested in tests/test_wrappers.py."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import agents
from sc3jax.agents import networks, ppo
from sc3jax.agents.distributions import bernoulli_entropy, bernoulli_log_prob
from sc3jax.agents.ppo import losses
from sc3jax.evaluation import evaluate
from sc3jax.loop import scenario as sc
from sc3jax.loop import wrappers

#: A tiny scheduling trainer: 4 envs × 32 steps per update, 3 updates.
TINY = ppo.PPOConfig(
    total_steps=3 * 128, num_envs=4, num_steps=32, minibatch_size=64, epochs=2,
    action="scheduling",
)  # fmt: skip
#: Enough to learn a schedule at 40 kHz in a few seconds (cf. tests/test_ppo.py LEARN).
LEARN = ppo.PPOConfig(
    total_steps=20 * 512, num_envs=8, num_steps=64, minibatch_size=128, epochs=4,
    learning_rate=1e-3, reward="expected", reward_scale=0.1, action="scheduling",
)  # fmt: skip


@pytest.fixture(scope="module")
def small_scenario():
    return sc.paper_scenario(B_max=40e3, horizon=20)


@pytest.fixture(scope="module")
def tiny_train():
    return functools.partial(agents.train, config=TINY, compiler_options=agents.FAST_COMPILE)


def _logits(params, obs, config):
    """The actor head's K outputs (the Bernoulli logits of a scheduling agent)."""
    return networks.apply(params, obs, config.network, 4, config.hidden)[0]


# --------------------------------------------------------------------------- pieces


def test_config_action_field():
    assert ppo.PPOConfig().action == "allocation"
    assert ppo.PPOConfig(action="scheduling") != ppo.PPOConfig()
    with pytest.raises(ValueError, match="PPOConfig.action"):
        ppo.PPOConfig(action="discrete")


def test_bernoulli_log_prob_and_entropy(x64):
    logits = jnp.array([0.0, 2.0, -1.0])
    mask = jnp.array([1.0, 0.0, 1.0])
    p = 1 / (1 + np.exp(-np.array([0.0, 2.0, -1.0])))
    want = math.log(p[0]) + math.log(1 - p[1]) + math.log(p[2])
    np.testing.assert_allclose(bernoulli_log_prob(mask, logits), want, rtol=1e-12)
    h = -(p * np.log(p) + (1 - p) * np.log(1 - p))
    np.testing.assert_allclose(bernoulli_entropy(logits), h.sum(), rtol=1e-12)
    np.testing.assert_allclose(bernoulli_entropy(jnp.zeros(4)), 4 * math.log(2), rtol=1e-12)
    # Batched over leading axes, stable at large logits.
    big = jnp.array([[50.0, -50.0]])
    np.testing.assert_allclose(bernoulli_log_prob(jnp.array([[1.0, 0.0]]), big), 0.0, atol=1e-12)
    assert np.all(np.isfinite(bernoulli_log_prob(jnp.array([[0.0, 1.0]]), big)))
    assert bernoulli_entropy(big).shape == (1,)


def test_ppo_loss_scheduling_uses_bernoulli(x64, small_scenario):
    cfg = ppo.PPOConfig(action="scheduling", ent_coef=0.01)
    state = jax.jit(ppo.init_state, static_argnums=2)(jax.random.key(0), small_scenario, cfg)
    obs = jax.tree.map(lambda x: jnp.broadcast_to(x, (5,) + x.shape[1:]), state.obs)
    logits = jax.jit(_logits, static_argnums=2)(state.params, obs, cfg)
    mask = jnp.array([[1, 0, 1, 0], [0, 0, 0, 0], [1, 1, 1, 1], [0, 1, 0, 1], [1, 0, 0, 0]], float)
    batch = losses.Batch(obs, mask, bernoulli_log_prob(mask, logits), jnp.arange(5.0), jnp.ones(5))
    _, aux = jax.jit(ppo.ppo_loss, static_argnums=(2, 3))(state.params, batch, cfg, 4)
    np.testing.assert_allclose(aux["entropy"], jnp.mean(bernoulli_entropy(logits)), rtol=1e-6)
    np.testing.assert_allclose(aux["approx_kl"], 0.0, atol=1e-12)  # ratio 1 at the old policy
    # Near-zero initial logits (policy head gain 0.01): p ≈ 1/2 for every sensor.
    np.testing.assert_allclose(aux["entropy"], 4 * math.log(2), rtol=1e-3)


@pytest.mark.slow  # its own rollout program; the scheduling step: tests/test_wrappers.py
def test_rollout_actions_are_masks(small_scenario):
    cfg = ppo.PPOConfig(total_steps=64, num_envs=4, num_steps=16, minibatch_size=64,
                        action="scheduling")  # fmt: skip
    state = ppo.init_state(jax.random.key(1), small_scenario, cfg)
    state, traj = jax.jit(ppo.collect_rollout, static_argnums=3)(
        jax.random.key(2), state, small_scenario, cfg
    )
    a = np.asarray(traj.action)
    assert a.shape == (16, 4, 4) and set(np.unique(a)) <= {0.0, 1.0}
    assert 0.3 < a.mean() < 0.7  # p ≈ 1/2 at init
    logits = _logits(state.params, traj.obs, cfg)
    np.testing.assert_allclose(traj.log_prob, bernoulli_log_prob(traj.action, logits), rtol=1e-5)
    assert np.all(np.isfinite(np.asarray(traj.cost)))


@pytest.mark.slow  # compiles the scheduling actor and its evaluation
def test_policy_action_and_agent_scheme(small_scenario):
    state = ppo.init_state(jax.random.key(0), small_scenario, TINY)
    obs = jax.tree.map(lambda x: x[0], state.obs)
    logits = _logits(state.params, obs, TINY)
    m = ppo.policy_action(state.params, obs, TINY)
    np.testing.assert_array_equal(m, (logits > 0).astype(m.dtype))
    env_state = jax.tree.map(lambda x: x[0], state.env_state)
    B = agents.agent_scheme(state, TINY)(jax.random.key(0), env_state, small_scenario)
    np.testing.assert_allclose(B, wrappers.schedule_to_bandwidth(m, small_scenario.B_max))
    # The allocation agent's scheme is the paper's action map of the mean action.
    alloc = dataclasses.replace(TINY, action="allocation")
    B = agents.agent_scheme(state, alloc)(jax.random.key(0), env_state, small_scenario)
    a = ppo.policy_action(state.params, obs, alloc)
    np.testing.assert_allclose(B, wrappers.action_to_bandwidth(a, small_scenario.B_max), rtol=1e-6)


# --------------------------------------------------------------------------- training


@pytest.mark.slow  # a second trainer program (vmapped); tests/test_ppo.py checks vmap = runs
def test_vmap_over_seeds_equals_two_runs_and_no_nan(tiny_train, small_scenario):
    keys = jax.random.split(jax.random.key(3), 2)
    states, m = agents.train_many(keys, small_scenario, TINY, agents.FAST_COMPILE)
    assert m["cost"].shape == (2, TINY.num_updates)
    assert not np.allclose(m["cost"][0], m["cost"][1])
    for i in range(2):
        s1, m1 = tiny_train(keys[i], small_scenario)
        for k in ("cost", "policy_loss", "value_loss", "entropy"):
            np.testing.assert_allclose(m[k][i], m1[k], rtol=2e-3, atol=1e-5, err_msg=f"{k} {i}")
        for a, b in zip(jax.tree.leaves(states.params), jax.tree.leaves(s1.params), strict=True):
            np.testing.assert_allclose(a[i], b, atol=1e-4)
    for k in ("cost", "policy_loss", "value_loss", "entropy", "approx_kl"):
        assert np.all(np.isfinite(m[k])), k
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(states.params))
    # The Gaussian log-std is unused by a scheduling agent: it stays at its init.
    np.testing.assert_array_equal(states.params["params"]["log_std"], 0.0)


@pytest.mark.slow  # trains the scheduling policy
def test_no_nan_at_20khz_with_terminations(tiny_train):
    s = sc.paper_scenario(B_max=20e3, horizon=20)
    state, m = tiny_train(jax.random.key(0), s)
    assert m["cost"].shape == (TINY.num_updates,) and int(state.update) == TINY.num_updates
    for k in ("cost", "policy_loss", "value_loss", "entropy", "approx_kl"):
        assert np.all(np.isfinite(m[k])), k
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state.params))
    # The Gaussian log-std is unused by a scheduling agent: it stays at its init.
    np.testing.assert_array_equal(state.params["params"]["log_std"], 0.0)
    # the entropy of K Bernoullis is at most K log 2
    assert np.all(np.asarray(m["entropy"]) <= 4 * math.log(2) + 1e-5)


def _random_mask(key, state, scenario):
    mask = jax.random.bernoulli(key, 0.5, (scenario.num_sensors,)).astype(jnp.float32)
    return wrappers.schedule_to_bandwidth(mask, scenario.B_max)


@pytest.mark.slow  # ~1 min: a 10k-step training run and two evaluations
def test_learning_beats_random_schedule(small_scenario):
    s = small_scenario
    state, m = agents.train(jax.random.key(0), s, LEARN, agents.FAST_COMPILE)
    assert np.all(np.isfinite(m["cost"]))
    key = jax.random.key(99)
    trained = evaluate(s, agents.as_scheme(state, LEARN), key, episodes=256)
    rand = evaluate(s, _random_mask, key, episodes=256)
    assert trained.cost_mean < 0.85 * rand.cost_mean, (trained.cost_mean, rand.cost_mean)
    # Entropy falls as the schedule becomes (more) deterministic.
    assert m["entropy"][-1] < m["entropy"][0]
