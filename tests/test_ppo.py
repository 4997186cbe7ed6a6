"""PPO trainer (sc3jax.agents.ppo, model §4): GAE, loss pieces, rollouts, vmapped training,
the compile cache of agents.train / train_many, learning."""

import dataclasses
import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import agents, devices
from sc3jax.agents import core, networks, ppo
from sc3jax.agents.distributions import gaussian_entropy, gaussian_log_prob
from sc3jax.agents.normalization import RunningStats
from sc3jax.agents.ppo import losses
from sc3jax.loop import env, wrappers
from sc3jax.loop import scenario as sc

#: A tiny trainer (the paper's network): 4 envs × 32 steps per update, 3 updates. Tests
#: share its compiled program (same config, same scenario statics) to stay fast.
TINY = ppo.PPOConfig(total_steps=3 * 128, num_envs=4, num_steps=32, minibatch_size=64, epochs=2)
#: Rollout tests: the other network, observation normalisation and the expected reward.
ROLL = ppo.PPOConfig(
    total_steps=48, num_envs=4, num_steps=12, minibatch_size=48, epochs=1, network="mlp",
    normalize_obs=True, reward="expected", reward_scale=0.1,
)  # fmt: skip


@pytest.fixture(scope="module")
def small_scenario():
    return sc.paper_scenario(B_max=40e3, horizon=20)


# --------------------------------------------------------------------------- config


def test_default_config_is_the_paper_setting():
    c = ppo.PPOConfig()
    assert (c.total_steps, c.learning_rate, c.num_envs, c.num_steps) == (400_000, 2e-4, 1, 2048)
    assert (c.minibatch_size, c.epochs, c.gamma, c.gae_lambda, c.clip) == (256, 10, 0.99, 0.95, 0.2)
    assert (c.ent_coef, c.vf_coef, c.max_grad_norm, c.adam_eps) == (0.0, 0.5, 0.5, 1e-5)
    assert c.normalize_advantages and not c.normalize_obs and not c.anneal_lr
    assert (c.network, c.reward, c.reward_scale) == ("three_path", "sampled", 1.0)
    assert c.num_updates == 195 and c.num_minibatches == 8 and c.batch_size == 2048
    assert hash(c) == hash(ppo.PPOConfig())  # static / hashable


@pytest.mark.parametrize(
    "field, value",
    [
        ("num_envs", 0),
        ("num_steps", 2.5),
        ("minibatch_size", 300),  # does not divide 2048
        ("minibatch_size", 4096),
        ("total_steps", 1000),  # fewer than one update
        ("epochs", True),
        ("learning_rate", 0.0),
        ("gamma", 1.5),
        ("gamma", "0.9"),
        ("gae_lambda", -0.1),
        ("clip", -0.2),
        ("ent_coef", -1.0),
        ("vf_coef", math.nan),
        ("network", "cnn"),
        ("reward", "dense"),
        ("reward_scale", 0.0),
        ("normalize_obs", "yes"),
    ],
)
def test_config_validation(field, value):
    with pytest.raises(ValueError, match=f"PPOConfig.{field}"):
        ppo.PPOConfig(**{field: value})


# --------------------------------------------------------------------------- GAE and losses


def _gae_numpy(r, v, last_v, term, trunc, trunc_v, gamma, lam):
    T, N = r.shape
    adv = np.zeros((T, N))
    for n in range(N):
        a_next = 0.0
        for t in reversed(range(T)):
            if term[t, n]:
                target, a_next = r[t, n], 0.0
            elif trunc[t, n]:
                target, a_next = r[t, n] + gamma * trunc_v[t, n], 0.0
            else:
                v_next = v[t + 1, n] if t + 1 < T else last_v[n]
                target = r[t, n] + gamma * v_next
            a_next = target - v[t, n] + gamma * lam * a_next
            adv[t, n] = a_next
    return adv


def test_gae_matches_numpy_loop_with_truncation_and_termination(x64):
    rng = np.random.default_rng(0)
    T, N, gamma, lam = 40, 3, 0.97, 0.9
    r, v, trunc_v = (rng.normal(size=(T, N)) for _ in range(3))
    last_v = rng.normal(size=N)
    u = rng.uniform(size=(T, N))
    term, trunc = u < 0.1, (u >= 0.1) & (u < 0.2)
    term[-1, 0], trunc[-1, 1] = True, True  # episode ends exactly at the rollout end
    assert term.any() and trunc.any()
    adv, ret = ppo.compute_gae(
        jnp.asarray(r), jnp.asarray(v), jnp.asarray(last_v), jnp.asarray(term),
        jnp.asarray(trunc), jnp.asarray(trunc_v), gamma, lam,
    )  # fmt: skip
    expect = _gae_numpy(r, v, last_v, term, trunc, trunc_v, gamma, lam)
    np.testing.assert_allclose(adv, expect, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ret, expect + v, rtol=1e-12, atol=1e-12)


def test_gae_lambda_one_without_dones_is_discounted_return(x64):
    r = jnp.array([[1.0], [2.0], [3.0]])
    v = jnp.zeros((3, 1))
    f = jnp.zeros((3, 1), bool)
    adv, _ = ppo.compute_gae(r, v, jnp.array([10.0]), f, f, v, 0.5, 1.0)
    np.testing.assert_allclose(adv[:, 0], [1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 10, 2 + 1.5 + 2.5, 8.0])


def test_gaussian_log_prob_and_entropy(x64):
    x = jnp.array([1.7, -2.5, 0.3])  # outside [-1, 1]: the unclipped sample
    mu = jnp.array([0.2, -0.1, 0.0])
    log_std = jnp.array([0.0, 0.5, -1.0])
    sd = np.exp(np.asarray(log_std))
    expect = np.sum(
        -0.5 * ((np.asarray(x) - np.asarray(mu)) / sd) ** 2 - np.log(sd * np.sqrt(2 * np.pi))
    )
    np.testing.assert_allclose(gaussian_log_prob(x, mu, log_std), expect, rtol=1e-12)
    np.testing.assert_allclose(
        gaussian_entropy(log_std), np.sum(0.5 * np.log(2 * np.pi * np.e * sd**2)), rtol=1e-12
    )


def test_clipped_surrogate_hand_values(x64):
    ratio = jnp.array([0.5, 0.9, 1.0, 1.3, 1.3, 0.7])
    adv = jnp.array([1.0, -2.0, 3.0, 2.0, -1.0, -1.0])
    # min(rA, clip(r, .8, 1.2) A): 0.5; -1.8; 3.0; 2.4 (clipped); -1.3; -0.8 (clipped)
    expect = -np.mean([0.5, -1.8, 3.0, 2.4, -1.3, -0.8])
    np.testing.assert_allclose(losses.clipped_surrogate(ratio, adv, 0.2), expect, rtol=1e-12)


def test_normalize_advantages(x64):
    a = jnp.array([1.0, 2.0, 6.0])
    np.testing.assert_allclose(
        losses.normalize_advantages(a), (np.array([1, 2, 6]) - 3) / (np.std([1, 2, 6]) + 1e-8)
    )


def test_ppo_loss_matches_hand_computation(x64):
    K, B = 4, 16
    cfg = ppo.PPOConfig(ent_coef=0.01, vf_coef=0.5, clip=0.2)
    params = jax.jit(networks.init_params, static_argnums=(1, 2, 3))(
        jax.random.key(0), "three_path", (4, 4, 10), K
    )
    params["params"]["log_std"] = jnp.array([0.1, -0.2, 0.3, 0.0])
    keys = jax.random.split(jax.random.key(1), 8)
    obs = env.Observation(
        *(jax.random.normal(k, (B, s)) for k, s in zip(keys, (4, 4, 10), strict=False))
    )
    action = 2.0 * jax.random.normal(keys[3], (B, K))  # many outside [-1, 1]
    apply = jax.jit(networks.apply, static_argnums=(2, 3))
    mu0, ls0, _ = apply(params, obs, "three_path", K)
    old_logp = gaussian_log_prob(action, mu0, ls0) + 0.3 * jax.random.normal(keys[4], (B,))
    adv = 3.0 + 5.0 * jax.random.normal(keys[5], (B,))
    ret = jax.random.normal(keys[6], (B,))
    loss_fn = jax.jit(ppo.ppo_loss, static_argnums=(2, 3))
    loss, aux = loss_fn(params, losses.Batch(obs, action, old_logp, adv, ret), cfg, K)

    mean, log_std, value = (np.asarray(a) for a in apply(params, obs, "three_path", K))
    sd = np.exp(log_std)
    logp = np.sum(
        -0.5 * ((np.asarray(action) - mean) / sd) ** 2 - log_std - 0.5 * np.log(2 * np.pi), -1
    )
    ratio = np.exp(logp - np.asarray(old_logp))
    a = np.asarray(adv)
    a = (a - a.mean()) / (a.std() + 1e-8)  # per-minibatch normalisation
    pg = -np.mean(np.minimum(ratio * a, np.clip(ratio, 0.8, 1.2) * a))
    vf = np.mean((value - np.asarray(ret)) ** 2)  # no ½
    ent = np.sum(0.5 + 0.5 * np.log(2 * np.pi) + log_std)
    np.testing.assert_allclose(aux["policy_loss"], pg, rtol=1e-10)
    np.testing.assert_allclose(aux["value_loss"], vf, rtol=1e-10)
    np.testing.assert_allclose(aux["entropy"], ent, rtol=1e-10)
    np.testing.assert_allclose(loss, pg + 0.5 * vf - 0.01 * ent, rtol=1e-10)
    np.testing.assert_allclose(aux["approx_kl"], np.mean(ratio - 1 - np.log(ratio)), rtol=1e-10)
    np.testing.assert_allclose(aux["clip_fraction"], np.mean(np.abs(ratio - 1) > 0.2))
    assert 0 < aux["clip_fraction"] < 1

    # Without normalisation, the raw advantages enter the surrogate.
    cfg_raw = dataclasses.replace(cfg, normalize_advantages=False)
    _, aux_raw = loss_fn(params, losses.Batch(obs, action, old_logp, adv, ret), cfg_raw, K)
    a = np.asarray(adv)
    pg_raw = -np.mean(np.minimum(ratio * a, np.clip(ratio, 0.8, 1.2) * a))
    np.testing.assert_allclose(aux_raw["policy_loss"], pg_raw, rtol=1e-10)


# --------------------------------------------------------------------------- rollouts


@pytest.mark.slow  # compiles a rollout on its own (the trainer's rollout: test_train_shapes)
def test_rollout(small_scenario):
    """Log-prob of the unclipped sample, the env sees the clipped action, auto-reset and
    truncation flags, the expected reward with its scale, running observation stats."""
    s = small_scenario.replace(horizon=5)
    cfg = ROLL
    fast = dict(compiler_options=agents.FAST_COMPILE)
    state = jax.jit(ppo.init_state, static_argnums=2, **fast)(jax.random.key(0), s, cfg)
    params = state.params
    params["params"]["log_std"] = jnp.full((4,), 0.7)  # wide: many samples beyond ±1
    state = state.replace(params=params)
    new_state, traj = jax.jit(ppo.collect_rollout, static_argnums=3, **fast)(
        jax.random.key(1), state, s, cfg
    )
    assert traj.action.shape == (12, 4, 4) and traj.reward.shape == (12, 4)
    assert np.mean(np.abs(traj.action) > 1) > 0.2
    mean, log_std, value = jax.jit(networks.apply, static_argnums=(2, 3))(
        params, traj.obs, "mlp", 4
    )
    np.testing.assert_allclose(
        traj.log_prob, gaussian_log_prob(traj.action, mean, log_std), rtol=1e-5, atol=1e-4
    )
    np.testing.assert_allclose(traj.value, value, rtol=1e-5, atol=1e-5)
    # Horizon 5, no early termination at 40 kHz in 5 cycles: truncation every 5th step.
    expect_trunc = (np.arange(1, 13) % 5 == 0)[:, None] & ~np.asarray(traj.terminated)
    np.testing.assert_array_equal(traj.truncated, expect_trunc)
    np.testing.assert_array_equal(traj.done, traj.truncated | traj.terminated)
    assert int(new_state.episode_length[0]) == 12 % 5
    # Expected reward: −(tr(S V) + tr(M P_t)), times reward_scale.
    tr_SV = float(jnp.trace(s.S @ s.V))
    assert np.all(np.asarray(traj.expected_cost) >= tr_SV - 1e-4)
    np.testing.assert_allclose(traj.reward, -0.1 * traj.expected_cost, rtol=1e-6)
    # The environment saw the clipped action: replay step 0 of env 0.
    env_keys = jax.random.split(jax.random.split(jax.random.key(1))[1], 12 * 4).reshape(12, 4)
    e0 = jax.tree.map(lambda x: x[0], state.env_state)
    step = jax.jit(wrappers.agent_step("allocation", auto_reset=True))
    *_, info = step(env_keys[0, 0], e0, jnp.clip(traj.action[0, 0], -1, 1), s)
    np.testing.assert_allclose(info["cost"], traj.cost[0, 0], rtol=1e-5)
    # normalize_obs: stats counted every observation seen, and the policy saw normalised ones.
    np.testing.assert_allclose(new_state.obs_stats.count, 12 * 4 + 1e-4, rtol=1e-6)
    assert np.abs(np.asarray(traj.obs.xhat)).max() <= cfg.obs_clip
    with pytest.raises(ValueError, match="obs_stats"):
        ppo.policy_action(params, traj.obs, cfg)


def test_running_stats_match_numpy(x64):
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (1, 5, 17)]
    stats = RunningStats.create((4, 4, 4))
    for b in batches:
        o = env.Observation(jnp.asarray(b), jnp.asarray(b), jnp.asarray(b))
        stats = stats.update(o)
    allb = np.concatenate(batches)
    np.testing.assert_allclose(stats.mean.channel, allb.mean(0), rtol=1e-4)
    np.testing.assert_allclose(stats.var.xhat, allb.var(0), rtol=1e-3)
    z = stats.normalize(env.Observation(*(jnp.asarray(allb),) * 3), clip=10.0)
    np.testing.assert_allclose(np.asarray(z.cov).mean(0), 0.0, atol=1e-3)


# --------------------------------------------------------------------------- training


@pytest.fixture(scope="module")
def tiny_train():
    # Compiled once (fast XLA options: these runs are tiny), shared by the tests.
    return functools.partial(agents.train, config=TINY, compiler_options=agents.FAST_COMPILE)


def test_train_shapes_metrics_and_policy_action(small_scenario, tiny_train):
    state, m = tiny_train(jax.random.key(0), small_scenario)
    n = TINY.num_updates
    for key in (
        "episode_return", "episode_length", "episodes", "cost", "expected_cost", "policy_loss",
        "value_loss", "entropy", "approx_kl", "clip_fraction", "explained_variance", "env_steps",
    ):  # fmt: skip
        assert m[key].shape == (n,), key
    np.testing.assert_array_equal(m["env_steps"], 128 * np.arange(1, n + 1))
    assert int(state.update) == n
    for key in ("cost", "policy_loss", "value_loss", "entropy", "approx_kl"):
        assert np.all(np.isfinite(m[key])), key
    _, obs = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.key(2), 5), small_scenario)
    a = ppo.policy_action(state.params, obs, TINY)
    assert a.shape == (5, 4) and np.all(np.abs(a) <= 1)
    actor = agents.make_actor(state, TINY)
    np.testing.assert_array_equal(actor(obs), a)
    one = jax.tree.map(lambda x: x[0], obs)
    np.testing.assert_allclose(jax.jit(actor)(one), a[0], rtol=1e-5, atol=1e-6)


@pytest.mark.slow  # separate trainings next to the batched one
def test_vmap_over_seeds_and_scenarios_equals_separate_runs(tiny_train):
    """train_many over 3 (key, scenario) pairs: two seeds on one scenario, and three
    scenarios (a stack), each equal to its own single run."""
    s40, s100 = (sc.paper_scenario(scenario_seed=i, B_max=b, horizon=20)
                 for i, b in ((0, 40e3), (1, 100e3)))  # fmt: skip
    scenarios = [s40, s40, s100]
    keys = jax.random.split(jax.random.key(3), 3)
    states, m = agents.train_many(keys, sc.stack(scenarios), TINY, agents.FAST_COMPILE)
    assert m["cost"].shape == (3, TINY.num_updates)
    assert not np.allclose(m["cost"][0], m["cost"][1])  # the seeds differ
    for i, s in enumerate(scenarios):
        s1, m1 = tiny_train(keys[i], s)
        for k in ("cost", "policy_loss", "value_loss", "episode_return"):
            np.testing.assert_allclose(m[k][i], m1[k], rtol=2e-3, atol=1e-5, err_msg=f"{k} {i}")
        np.testing.assert_allclose(
            states.params["params"]["log_std"][i], s1.params["params"]["log_std"], atol=1e-5
        )
    # An unbatched scenario is shared by all keys (same compiled program).
    _, m_shared = agents.train_many(keys, s40, TINY, agents.FAST_COMPILE)
    np.testing.assert_allclose(m_shared["cost"][:2], m["cost"][:2], rtol=1e-5)
    with pytest.raises(ValueError, match="keys"):
        agents.train_many(keys[:2], sc.stack(scenarios), TINY)


@pytest.mark.slow  # compiles the batched trainer (trace counts)
def test_train_and_train_many_compile_once_per_config(small_scenario, tiny_train):
    """agents.train / train_many called again with the same config and shapes reuse the
    compiled program: a hit of core.compiled_train's cache, no new executable in the jitted
    function, also for another scenario with the same statics (scenarios are traced)."""
    opts = core.options_key(agents.FAST_COMPILE)
    other = sc.paper_scenario(B_max=60e3, horizon=20)
    for batched, run in (
        (False, lambda k, s: tiny_train(k, s)),
        (True, lambda k, s: agents.train_many(jax.random.split(k, 3), s, TINY,
                                              agents.FAST_COMPILE)),
    ):  # fmt: skip
        run(jax.random.key(0), small_scenario)  # compiled here or by an earlier test
        # the cache entries `train` and `train_many` (blocks per device on the mesh) use
        given = ((), devices.batch_mesh()) if batched else ()
        fn = core.compiled_train(agents.spec_of(TINY).make_train, TINY, batched, opts, *given)
        executables = fn._cache_size()
        assert executables >= 1
        info = core.compiled_train.cache_info()
        run(jax.random.key(1), small_scenario)
        run(jax.random.key(2), other)
        after = core.compiled_train.cache_info()
        assert (after.hits, after.misses) == (info.hits + 2, info.misses), batched
        assert fn._cache_size() == executables, batched
    # a different config is a different program
    info = core.compiled_train.cache_info()
    assert core.compiled_train(agents.spec_of(TINY).make_train, ROLL, False, opts) is not fn
    assert core.compiled_train.cache_info().misses == info.misses + 1


def test_no_nan_at_20khz_with_terminations(tiny_train):
    s = sc.paper_scenario(B_max=20e3, horizon=20)
    state, m = tiny_train(jax.random.key(0), s)
    assert np.sum(m["episodes"]) > 0
    for k in ("cost", "policy_loss", "value_loss", "entropy", "approx_kl", "episode_return"):
        assert np.all(np.isfinite(m[k])), k
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state.params))


@functools.partial(jax.jit, static_argnums=(3, 4), compiler_options=agents.FAST_COMPILE)
def _eval_costs(params, scenario, key, config, episodes=256):
    """Mean per-cycle cost over full-horizon episodes (common random numbers) of
    [the trained mean action, uniform random actions, equal allocation]."""

    def episode(k, scheme):
        k0, k1 = jax.random.split(k)
        st, obs = env.reset(k0, scenario)

        def body(c, kk):
            st, obs = c
            k_act, k_env = jax.random.split(kk)
            actions = jnp.stack([
                ppo.policy_action(params, obs, config),
                jax.random.uniform(k_act, (4,), minval=-1.0, maxval=1.0),
                jnp.zeros((4,)),
            ])  # fmt: skip
            st, obs, _, _, info = wrappers.step(k_env, st, actions[scheme], scenario)
            return (st, obs), info["cost"]

        _, costs = jax.lax.scan(body, (st, obs), jax.random.split(k1, scenario.horizon))
        return costs.mean()

    keys = jax.random.split(key, episodes)
    per_scheme = jax.vmap(lambda scheme: jax.vmap(episode, (0, None))(keys, scheme))
    return per_scheme(jnp.arange(3)).mean(axis=1)


#: Enough to learn at 40 kHz on a CPU in about a second (plus compile): the low-variance
#: expected reward, a larger step size and a smaller batch than the paper's.
LEARN = ppo.PPOConfig(
    total_steps=20 * 512, num_envs=8, num_steps=64, minibatch_size=128, epochs=4,
    learning_rate=1e-3, reward="expected", reward_scale=0.1,
)  # fmt: skip


@pytest.mark.slow  # ~1 min: a 10k-step run (the tiny runs above check the trainer's pieces)
def test_learning_beats_random_and_equal_and_cost_falls(small_scenario):
    s = small_scenario
    state, m = agents.train(jax.random.key(0), s, LEARN, agents.FAST_COMPILE)
    cost = np.asarray(m["cost"])
    assert cost[-5:].mean() < 0.9 * cost[:5].mean(), cost
    key = jax.random.key(99)
    trained, rand, equal = np.asarray(_eval_costs(state.params, s, key, LEARN))
    assert trained < 0.85 * rand, (trained, rand)
    assert trained < 0.95 * equal, (trained, equal)


@pytest.mark.slow
def test_paper_setting_beats_equal_allocation_at_50khz():
    """The paper's PPO settings (4e5 steps, ~40 s on 2 CPU cores) at the default 50 kHz."""
    s = sc.paper_scenario()
    config = ppo.PPOConfig()
    state, m = agents.train(jax.random.key(0), s, config)
    assert np.all(np.isfinite(m["cost"]))
    trained, rand, equal = np.asarray(_eval_costs(state.params, s, jax.random.key(5), config, 1000))
    assert trained < 0.85 * equal < rand, (trained, equal, rand)


@pytest.mark.slow  # six single trainings next to the batched one
def test_hyperparameter_grid_compiles_once_and_equals_single_runs(small_scenario):
    """3 learning rates × 2 seeds as traced leaves: one executable for this grid and for
    another grid of the same fields, and each agent equals its own single run."""
    rates = np.repeat([1e-4, 3e-4, 1e-3], 2)
    keys = jax.random.split(jax.random.key(7), 2)[np.tile([0, 1], 3)]
    grid = {"learning_rate": rates}
    states, m = agents.train_many(keys, small_scenario, TINY, agents.FAST_COMPILE, grid)
    opts = core.options_key(agents.FAST_COMPILE)
    base = dataclasses.replace(TINY, learning_rate=ppo.PPOConfig.learning_rate)
    fn = core.compiled_train(ppo.make_train, base, True, opts, ("learning_rate",),
                             devices.batch_mesh())  # fmt: skip
    assert fn._cache_size() == 1
    agents.train_many(keys, small_scenario, TINY, agents.FAST_COMPILE,
                      {"learning_rate": rates * 2})  # fmt: skip
    assert fn._cache_size() == 1  # new values, same program
    for i, rate in enumerate(rates):
        single = dataclasses.replace(TINY, learning_rate=float(rate))
        s1, m1 = agents.train(keys[i], small_scenario, single, agents.FAST_COMPILE)
        for k in ("cost", "policy_loss", "value_loss"):
            np.testing.assert_allclose(m[k][i], m1[k], rtol=2e-3, atol=1e-5, err_msg=f"{k} {i}")
        chex.assert_trees_all_close(agents.select_agent(states, i).params, s1.params,
                                    rtol=1e-3, atol=1e-5)  # fmt: skip
    assert not np.allclose(m["value_loss"][0], m["value_loss"][2])  # the rates differ


@pytest.mark.parametrize(
    "grid, match",
    [({"learning_rate": [1e-3, -1.0]}, "learning_rate"), ({"hidden": [64, 64]}, "traceable"),
     ({"gamma": [0.9]}, "needs 2 values")],
)  # fmt: skip
def test_hyperparameter_grid_is_checked_first(small_scenario, grid, match):
    keys = jax.random.split(jax.random.key(0), 2)
    with pytest.raises(ValueError, match=match):
        agents.train_many(keys, small_scenario, TINY, agents.FAST_COMPILE, grid)
