"""The Gymnasium view of the JAX environment (sc3jax.compat.gym; skipped without gymnasium)."""

import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from sc3jax import paper_scenario  # noqa: E402
from sc3jax.compat.gym import ENV_ID, INFO_KEYS, SC3GymEnv  # noqa: E402


@pytest.fixture(scope="module")
def scenario():
    return paper_scenario()


@pytest.mark.parametrize("observation", ["flat", "dict"])
def test_check_env_passes_without_warnings(scenario, observation):
    assert gym.spec(ENV_ID).entry_point == "sc3jax.compat.gym:SC3GymEnv"
    env = gym.make(ENV_ID, scenario=scenario, observation=observation)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []


def test_seeded_episode_is_reproducible_and_info_is_numpy(scenario):
    env = SC3GymEnv(scenario)
    K = scenario.num_sensors
    actions = np.random.default_rng(0).uniform(-1, 1, (scenario.horizon, K)).astype(np.float32)

    def episode(seed):
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for t, a in enumerate(actions):  # noqa: B007 (t is read after the loop)
            obs, reward, terminated, truncated, info = env.step(a)
            out.append(obs)
            assert isinstance(reward, float) and obs.dtype == np.float32
            assert env.observation_space.contains(obs)
            assert set(INFO_KEYS) <= set(info) and all(
                isinstance(info[k], np.ndarray) for k in INFO_KEYS
            )
            assert reward == pytest.approx(-(info["state_cost"] + info["input_cost"]), rel=1e-5)
            np.testing.assert_allclose(info["bandwidth"].sum(), scenario.B_max, rtol=1e-5)
            if terminated or truncated:
                break
        return np.stack(out), t, truncated

    a, t_a, trunc = episode(5)
    b, _, _ = episode(5)
    c, _, _ = episode(6)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[0], c[0])
    assert trunc == (t_a == scenario.horizon - 1)
    channel, xhat, cov = env.split_observation(a[0])
    assert channel.shape == (K,) and np.all(xhat == 0) and cov.shape == (K * (K + 1) // 2,)


def test_constructor_seed_and_render_mode(scenario):
    e1, e2 = SC3GymEnv(scenario, seed=3), SC3GymEnv(scenario, seed=3)
    np.testing.assert_array_equal(e1.reset()[0], e2.reset()[0])
    with pytest.raises(ValueError, match="render_mode"):
        SC3GymEnv(scenario, render_mode="human")
    with pytest.raises(RuntimeError, match="reset"):
        SC3GymEnv(scenario).step(np.zeros(scenario.num_sensors, np.float32))


@pytest.mark.parametrize(
    "action, message",
    [
        (np.zeros(3), r"must have shape \(4,\), got \(3,\)"),
        (np.zeros((2, 2)), r"must have shape \(4,\), got \(2, 2\)"),
        (np.array([0.0, np.nan, 0.0, 0.0]), "must be finite"),
        (np.array([0.0, np.inf, 0.0, 0.0]), "must be finite"),
        ("four", "must be numeric"),
    ],
)
def test_bad_actions_are_refused(scenario, action, message):
    env = SC3GymEnv(scenario)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=rf"SC3GymEnv.step: action {message}"):
        env.step(action)
