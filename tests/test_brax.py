"""SC3BraxEnv (sc3jax.compat.brax): the brax Env interface, the shared training reward,
fresh episodes under brax's auto-reset, gradients, and brax's own trainers (PPO here; SAC
and APG marked slow). Skipped without brax."""

import pytest

pytest.importorskip("brax")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from brax.envs.base import Env  # noqa: E402
from brax.envs.wrappers import training as brax_training  # noqa: E402

from sc3jax.compat.brax import SC3BraxEnv, brax_scheme, flat_obs, split_obs  # noqa: E402
from sc3jax.evaluation import evaluate  # noqa: E402
from sc3jax.loop import env as sc3env  # noqa: E402
from sc3jax.loop import wrappers  # noqa: E402
from sc3jax.loop.reward import cost_floor, make_training_reward  # noqa: E402
from sc3jax.loop.scenario import paper_scenario  # noqa: E402


@pytest.fixture(scope="module")
def scenario():
    return paper_scenario()


@pytest.fixture(scope="module")
def benv(scenario):
    return SC3BraxEnv(scenario)


def test_interface(benv, scenario):
    assert isinstance(benv, Env)
    K, n, m = sc3env.observation_sizes(scenario)
    assert benv.observation_size == K + n + m
    assert benv.action_size == K
    assert benv.backend == "sc3jax"
    assert benv.episode_length == scenario.horizon
    s = jax.jit(benv.reset)(jax.random.PRNGKey(0))
    assert s.obs.shape == (benv.observation_size,) and s.obs.dtype == jnp.float32
    s2 = jax.jit(benv.step)(s, jnp.zeros(K))
    assert s2.obs.dtype == jnp.float32 and s2.reward.dtype == jnp.float32
    assert float(s2.reward) == pytest.approx(-float(s2.metrics["cost"]), rel=1e-6)
    assert int(s2.pipeline_state.t) == 1 and float(s2.done) == 0.0
    assert jax.tree.structure(s) == jax.tree.structure(s2)  # scan-able carry
    # the flat layout matches sc3jax's observation groups
    o = sc3env.observe(s2.pipeline_state, scenario)
    np.testing.assert_allclose(s2.obs, flat_obs(o), rtol=1e-5)
    back = split_obs(s2.obs, scenario)
    np.testing.assert_allclose(back.cov, o.cov, rtol=1e-6)
    with pytest.raises(ValueError, match="reward"):
        SC3BraxEnv(scenario, reward="bogus")


def test_bad_actions(benv, scenario):
    K = scenario.num_sensors
    s = jax.jit(benv.reset)(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=rf"action must have shape \({K},\) per environment"):
        benv.step(s, jnp.zeros(K + 1))
    step = jax.jit(benv.step)
    clean = step(s, jnp.zeros(K))
    dirty = step(s, jnp.zeros(K).at[1].set(jnp.nan).at[2].set(jnp.inf))
    assert float(clean.metrics["nonfinite_action"]) == 0.0
    assert float(dirty.metrics["nonfinite_action"]) == 1.0  # reported, and acted as 0
    np.testing.assert_array_equal(dirty.obs, clean.obs)
    assert np.isfinite(float(dirty.reward))


def test_expected_reward(scenario):
    """ "expected" is −scale·(tr(SV) + tr(M P_t)), as for every sc3jax trainer (the metric
    expected_cost is tr(M P_t) alone)."""
    e = SC3BraxEnv(scenario, reward="expected", reward_scale=0.1)
    s = e.step(e.reset(jax.random.PRNGKey(1)), jnp.zeros(scenario.num_sensors))
    expected = float(cost_floor(scenario)) + float(s.metrics["expected_cost"])
    assert float(s.reward) == pytest.approx(-0.1 * expected, rel=1e-6)


@pytest.mark.parametrize("kind", ["sampled", "expected"])
def test_reward_is_the_training_reward(scenario, kind):
    """The adapter's reward is loop.reward.make_training_reward of the allocation step it
    takes (step key = the first of split(info["rng"], 3)), for both kinds."""
    e = SC3BraxEnv(scenario, reward=kind, reward_scale=0.3)
    state = e.reset(jax.random.PRNGKey(2))
    action = jnp.asarray([0.4, -0.3, 0.9, -1.0])
    for _ in range(3):
        k_step = jax.random.split(state.info["rng"], 3)[0]
        _, _, reward, _, info = wrappers.step(k_step, state.pipeline_state, action, scenario)
        want, _ = make_training_reward(kind, 0.3, scenario)(reward, info)
        state = jax.jit(e.step)(state, action)
        np.testing.assert_allclose(state.reward, want, rtol=1e-5)
        np.testing.assert_allclose(state.metrics["cost"], info["cost"], rtol=1e-5)


def test_noise_advances(benv, scenario):
    """The key lives in info and advances: the same state stepped twice in a row (the key
    carried along) gets different noise."""
    s = benv.reset(jax.random.PRNGKey(2))
    a = jnp.zeros(scenario.num_sensors)
    s1 = benv.step(s, a)
    s1b = benv.step(s1.replace(pipeline_state=s.pipeline_state), a)
    assert not np.allclose(s1.pipeline_state.x, s1b.pipeline_state.x)


def test_autoreset_fresh_episodes(benv, scenario):
    """Under brax's wrap (Vmap + Episode + AutoReset), successive episodes of one env slot
    start from different x_1 and channels, with the obs matching the new state."""
    L = 5
    w = brax_training.wrap(benv, episode_length=L)
    s = jax.jit(w.reset)(jax.random.split(jax.random.PRNGKey(3), 2))
    step = jax.jit(w.step)
    a = jnp.zeros((2, scenario.num_sensors))
    firsts_x, firsts_h = [s.pipeline_state.x], [s.pipeline_state.h2]
    for i in range(3 * L):
        s = step(s, a)
        if (i + 1) % L == 0:
            assert np.all(np.asarray(s.done) == 1.0)
            assert np.all(np.asarray(s.pipeline_state.t) == 0)
            firsts_x.append(s.pipeline_state.x)
            firsts_h.append(s.pipeline_state.h2)
            obs = jax.vmap(lambda es: flat_obs(sc3env.observe(es, scenario)))(s.pipeline_state)
            np.testing.assert_allclose(s.obs, obs, rtol=1e-5, atol=1e-6)
    x = np.asarray(jnp.stack(firsts_x))  # (episodes, envs, n)
    h = np.asarray(jnp.stack(firsts_h))
    for e in range(x.shape[0]):
        for f in range(e + 1, x.shape[0]):
            assert not np.allclose(x[e], x[f]), (e, f)
            assert not np.allclose(h[e], h[f], rtol=1e-3, atol=0), (e, f)
    assert not np.allclose(x[:, 0], x[:, 1])  # and the two slots differ


def test_termination_resets(scenario):
    """An early termination (done before the horizon) is auto-reset to a fresh state."""
    sc = scenario.replace(cost_threshold=jnp.asarray(1e-6, scenario.B_max.dtype))
    w = brax_training.wrap(SC3BraxEnv(sc), episode_length=sc.horizon)
    s = jax.jit(w.reset)(jax.random.split(jax.random.PRNGKey(4), 1))
    step = jax.jit(w.step)
    xs = []
    for _ in range(sc.unstable_steps):
        s = step(s, jnp.zeros((1, sc.num_sensors)))
    assert float(s.done[0]) == 1.0 and float(s.info["truncation"][0]) == 0.0
    assert int(s.pipeline_state.t[0]) == 0
    xs.append(s.pipeline_state.x)
    for _ in range(sc.unstable_steps):
        s = step(s, jnp.zeros((1, sc.num_sensors)))
    xs.append(s.pipeline_state.x)
    assert not np.allclose(xs[0], xs[1])


def test_gradient_through_step(benv, scenario):
    s = benv.reset(jax.random.PRNGKey(5))

    def reward(a, state):
        return benv.step(state, a).reward

    g = jax.jit(jax.grad(reward))(jnp.zeros(scenario.num_sensors), s)
    assert np.all(np.isfinite(g))

    def ret(a):  # a few cycles of the same action: a longer differentiable chain
        st = s
        total = 0.0
        for _ in range(5):
            st = benv.step(st, a)
            total = total + st.reward
        return total

    g5 = jax.jit(jax.grad(ret))(jnp.full(scenario.num_sensors, 0.3))
    assert np.all(np.isfinite(g5)) and np.any(g5 != 0)


def _evaluate_policy(scenario, make_policy, params):
    scheme = brax_scheme(make_policy(params, deterministic=True))
    return evaluate(scenario, scheme, jax.random.PRNGKey(7), episodes=16, name="brax")


def test_brax_ppo_trains(benv, scenario):
    from brax.training.agents.ppo import train as ppo

    make_policy, params, metrics = ppo.train(
        benv,
        num_timesteps=640,
        episode_length=40,
        num_envs=4,
        batch_size=4,
        num_minibatches=2,
        unroll_length=20,
        num_updates_per_batch=1,
        num_evals=2,
        num_eval_envs=4,
        reward_scaling=0.01,
        normalize_observations=True,
        seed=0,
    )
    assert np.isfinite(float(metrics["eval/episode_reward"]))
    res = _evaluate_policy(scenario, make_policy, params)
    assert np.isfinite(res.cost_mean)


@pytest.mark.slow
def test_brax_sac_trains(benv, scenario):
    from brax.training.agents.sac import train as sac

    make_policy, params, metrics = sac.train(
        benv,
        num_timesteps=2000,
        episode_length=40,
        num_envs=4,
        batch_size=32,
        min_replay_size=200,
        max_replay_size=5000,
        num_evals=2,
        num_eval_envs=4,
        reward_scaling=0.01,
        seed=0,
    )
    assert np.isfinite(float(metrics["eval/episode_reward"]))
    assert np.isfinite(_evaluate_policy(scenario, make_policy, params).cost_mean)


@pytest.mark.slow
def test_brax_apg_trains(benv, scenario):
    from brax.training.agents.apg import train as apg

    make_policy, params, metrics = apg.train(
        benv,
        episode_length=40,
        policy_updates=4,
        horizon_length=20,
        num_envs=4,
        num_evals=2,
        num_eval_envs=4,
        learning_rate=1e-4,
        seed=0,
    )
    assert np.isfinite(float(metrics["eval/episode_reward"]))
    assert np.isfinite(_evaluate_policy(scenario, make_policy, params).cost_mean)


def test_gradient_guard_below_onset(benv, scenario):
    """A sensor with a tiny positive bandwidth (below its rate onset) gives a NaN gradient in
    sc3jax.loop.wrappers.step; the adapter's guard turns it into 0, so APG trajectories stay
    finite."""
    s = benv.reset(jax.random.PRNGKey(6))
    a = jnp.array([-0.999] + [0.0] * (scenario.num_sensors - 1))
    g = jax.jit(jax.grad(lambda a: benv.step(s, a).reward))(a)
    assert np.all(np.isfinite(g))
