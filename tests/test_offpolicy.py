"""Off-policy trainers (SAC, TD3): learning on a tiny budget, vmap = separate runs,
finite metrics, config validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import env, offpolicy, ppo
from sc3jax import scenario as sc
from sc3jax.evaluate import _result, episode_metrics, summarize

STEPS = 2000
#: Tiny learning runs (reward "expected", scale 0.1, the figure's option). SAC starts at
#: α = 0.1 (SB3 "auto_0.1"): from α = 1 the entropy bonus dominates the ≈ −1 rewards
#: for longer than this budget.
LEARN = {
    "sac": offpolicy.SACConfig(
        total_steps=STEPS, log_every=500, reward="expected", reward_scale=0.1, ent_coef_init=0.1
    ),
    "td3": offpolicy.TD3Config(
        total_steps=STEPS, log_every=500, reward="expected", reward_scale=0.1
    ),
}
#: vmap-vs-separate runs: short, small batch, training starts early.
SHORT = {
    "sac": offpolicy.SACConfig(total_steps=120, log_every=40, learning_starts=20, batch_size=32),
    "td3": offpolicy.TD3Config(
        total_steps=120, log_every=40, learning_starts=20, batch_size=32, num_envs=2
    ),
}


@pytest.fixture(scope="module")
def small_scenario():
    return sc.paper_scenario(B_max=40e3, horizon=20)


def _random_scheme(key, state, scenario):
    a = jax.random.uniform(key, (scenario.num_sensors,), minval=-1.0, maxval=1.0)
    return env.action_to_bandwidth(a, scenario.B_max)


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_learns_better_than_random(algo, small_scenario):
    config = LEARN[algo]
    state, metrics = offpolicy.train(jax.random.key(0), small_scenario, config)
    assert metrics["cost"].shape == (config.num_cycles,)
    np.testing.assert_array_equal(np.asarray(metrics["env_steps"]), [500, 1000, 1500, 2000])
    for k, v in metrics.items():
        if k != "actor_loss" or algo == "sac":
            assert np.all(np.isfinite(np.asarray(v))), k
    key = jax.random.key(123)
    agent = offpolicy.evaluate_offpolicy(small_scenario, state, config, key, 200)
    m = jax.jit(episode_metrics, static_argnums=(1, 3))(small_scenario, _random_scheme, key, 200)
    rand = _result("random", summarize(m), m["cost"], 200)
    assert agent.scheme == algo
    assert np.isfinite(agent.cost_mean)
    assert agent.cost_mean < rand.cost_mean, (agent.cost_mean, rand.cost_mean)
    # the deterministic actor is a valid allocation
    scheme = offpolicy.agent_scheme(state, config)
    s0, _ = env.reset(jax.random.key(1), small_scenario)
    B = scheme(jax.random.key(2), s0, small_scenario)
    assert B.shape == (small_scenario.num_sensors,)
    np.testing.assert_allclose(float(jnp.sum(B)), float(small_scenario.B_max), rtol=1e-5)


@pytest.mark.slow  # ~30 s each: two programs to compile (batched and unbatched)
@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_vmap_equals_separate_runs(algo, small_scenario):
    config = SHORT[algo]
    keys = jax.random.split(jax.random.key(5), 2)
    fast = ppo.FAST_COMPILE  # ~half the compile time; these runs are short
    states, metrics = offpolicy.train_many(keys, small_scenario, config, fast)
    for i in range(2):
        s, m = offpolicy.train(keys[i], small_scenario, config, fast)
        for k in m:
            np.testing.assert_allclose(
                np.asarray(metrics[k][i]), np.asarray(m[k]), rtol=2e-4, atol=2e-5, err_msg=k
            )
        a = jax.tree.leaves(jax.tree.map(lambda x, i=i: x[i], states.actor_params))
        for x, y in zip(a, jax.tree.leaves(s.actor_params), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=2e-5)
    assert np.all(np.isfinite(np.asarray(metrics["cost"])))
    assert np.all(np.isfinite(np.asarray(metrics["critic_loss"])))
    assert int(states.buffer.size[0]) == config.capacity == 120


@pytest.mark.parametrize(
    ("cls", "field", "value"),
    [
        (offpolicy.SACConfig, "batch_size", 0),
        (offpolicy.SACConfig, "tau", 1.5),
        (offpolicy.SACConfig, "ent_coef", "sometimes"),
        (offpolicy.SACConfig, "reward", "dense"),
        (offpolicy.SACConfig, "learning_rate", float("nan")),
        (offpolicy.TD3Config, "policy_delay", 0),
        (offpolicy.TD3Config, "target_noise_clip", -1.0),
        (offpolicy.TD3Config, "gamma", 0.0),
        (offpolicy.TD3Config, "log_every", 3),  # not a multiple of num_envs = 2
    ],
)
def test_config_validation(cls, field, value):
    kwargs = {field: value}
    if field == "log_every":
        kwargs["num_envs"] = 2
    with pytest.raises(ValueError, match=field):
        cls(**kwargs)


def test_defaults_are_sb3():
    s, t = offpolicy.SACConfig(), offpolicy.TD3Config()
    assert (s.learning_rate, s.buffer_size, s.learning_starts, s.batch_size) == (
        3e-4, 1_000_000, 100, 256,
    )  # fmt: skip
    assert (s.tau, s.gamma, s.train_freq, s.gradient_steps, s.ent_coef) == (
        0.005, 0.99, 1, 1, "auto",
    )  # fmt: skip
    assert (t.learning_rate, t.batch_size, t.policy_delay) == (1e-3, 256, 2)
    assert (t.target_policy_noise, t.target_noise_clip, t.exploration_noise) == (0.2, 0.5, 0.1)
    assert offpolicy.SACConfig(total_steps=5000, log_every=500).capacity == 5000
