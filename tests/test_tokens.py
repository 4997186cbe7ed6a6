"""The sensor-token policy (`sc3jax.agents.tokens`, model §6.4): its features against the
Kalman filter they summarise (float64), permutation equivariance, one set of weights for
any K, and the APG agent that trains it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import agents, env, paper_scenario
from sc3jax.agents import apg, networks, tokens
from sc3jax.deploy.export import export_actor_npz
from sc3jax.deploy.online import OnlineAllocator
from sc3jax.evaluation.evaluate import evaluate, paired_difference
from sc3jax.loop.wrappers import action_to_bandwidth

TINY = {"num_envs": 16, "window": 16, "hidden": 16}


@jax.jit
def _tokens_of(state, scenario):
    """The tokens of a state's observation (jitted: op-by-op dispatch is slow), batched
    states too."""
    observe = env.observe
    for _ in range(state.h2.ndim - 1):
        observe = jax.vmap(observe, in_axes=(0, None))
    return tokens.sensor_tokens(observe(state, scenario), scenario)


_posterior = jax.jit(env.posterior_cov)
# jitted too: initialising the token network op by op takes seconds
_init_apg = jax.jit(apg.init_state, static_argnums=2)
_init_params = jax.jit(networks.init_params, static_argnums=(1, 2, 3, 4))


@jax.jit
def _resets(keys, scenario):
    """The reset states, one per key."""
    return jax.vmap(env.reset, in_axes=(0, None))(keys, scenario)[0]


@jax.jit
def _inverted(state, scenario):
    """(P, |h|²) recovered from the state's observation."""
    obs = env.observe(state, scenario)
    P = tokens.covariance_from_observation(obs.cov, scenario.num_states)
    return P, tokens.channel_from_observation(obs.channel, scenario)


@jax.jit
def _scores(params, toks):
    return networks.TokenActor(16).apply(params, toks)


@jax.jit
def _visited_state(scenario, seed=0):
    """A state after a reset and three equal-split cycles (P away from P1; a scan, so one
    cycle is compiled, not three)."""
    key = jax.random.key(seed)
    state, _ = env.reset(key, scenario)
    B = jnp.full((scenario.num_sensors,), scenario.B_max / scenario.num_sensors)

    def cycle(state, k):
        return env.step_bandwidth(k, state, B, scenario)[0], None

    return jax.lax.scan(cycle, state, jax.random.split(key, 3))[0]


def test_observation_inverts_to_the_covariance_and_the_channel(x64):
    """P and |h|² recovered from the observation's scaled groups equal the state's."""
    s = paper_scenario(num_sensors=7, dtype=jnp.float64)
    state = _visited_state(s)
    P, h2 = _inverted(state, s)
    np.testing.assert_allclose(P, state.P, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(h2, state.h2, rtol=1e-10)


@pytest.mark.parametrize("mode", ["innovation", "second_moment"])
def test_worth_is_the_cost_one_sensor_alone_removes(x64, mode):
    """Each token's worth at share s equals tr(M P) − tr(M P_t) of the Kalman update with
    that sensor alone at s·B_max/K (the others silent), over tr(M P), float64."""
    s = paper_scenario(num_sensors=6, B_max=40e3, dtype=jnp.float64, signal_variance=mode)
    state = _visited_state(s, seed=3)
    got = _tokens_of(state, s)
    trace = float(jnp.sum(s.M * state.P))
    for j, share in enumerate(tokens.SHARES):
        for k in range(s.num_sensors):
            B = jnp.zeros((s.num_sensors,)).at[k].set(share * s.B_max / s.num_sensors)
            removed = trace - float(jnp.sum(s.M * _posterior(B, state, s)))
            np.testing.assert_allclose(got.sensors[k, 2 + j], removed / trace, rtol=1e-8,
                                       atol=1e-14)  # fmt: skip
    worths = np.asarray(got.sensors[:, 2 : 2 + len(tokens.SHARES)])
    assert np.all(np.diff(worths, axis=1) >= -1e-12)  # more bandwidth is worth no less
    np.testing.assert_allclose(got.context, [np.log1p(trace)], rtol=1e-12)
    # marginal: every sensor at B_max/K, then sensor k alone moved to share·B_max/K
    equal = jnp.full((s.num_sensors,), s.B_max / s.num_sensors)
    at_equal = float(jnp.sum(s.M * _posterior(equal, state, s)))
    first = 2 + 2 * len(tokens.SHARES)
    for j, share in enumerate(tokens.MARGINAL_SHARES):
        for k in range(s.num_sensors):
            moved = _posterior(equal.at[k].multiply(share), state, s)
            change = at_equal - float(jnp.sum(s.M * moved))
            np.testing.assert_allclose(got.sensors[k, first + j], change / trace, rtol=1e-7,
                                       atol=1e-13)  # fmt: skip


def test_affinity_is_the_squared_correlation_of_the_readings(x64):
    """ρ_kj = corr(c_kᵀx, c_jᵀx)² under the prior N(x̂, P): 1 for two sensors of one state
    (K = 8 sensors on 4 states), NumPy's correlation elsewhere."""
    s = paper_scenario(num_sensors=8, dtype=jnp.float64)
    state = _visited_state(s, seed=5)
    rho = np.asarray(_tokens_of(state, s).affinity)
    Y = np.asarray(s.C @ state.P @ s.C.T)
    corr = Y / np.sqrt(np.outer(np.diag(Y), np.diag(Y)))
    np.testing.assert_allclose(rho, corr**2, rtol=1e-9)
    np.testing.assert_allclose(rho[np.arange(4), np.arange(4) + 4], 1.0, rtol=1e-12)
    assert np.all(rho[np.triu_indices(4, 1)] < 1 - 1e-6)  # distinct states: correlated less


def _permuted(scenario, order):
    """The same scenario with its sensors listed in `order` (C, σ_w², g, p)."""
    return scenario.replace(C=scenario.C[order], sigma_w2=scenario.sigma_w2[order],
                            g=scenario.g[order], p=scenario.p[order])  # fmt: skip


@jax.jit
def _random_actor(key):
    """Token-actor weights of unit scale (the initial 0.01 output gain hides errors)."""
    params = networks.TokenActor(16).init(key, tokens.dummy_tokens())
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(
        tree,
        [
            jax.random.normal(k, x.shape) / np.sqrt(max(x.shape[0], 1))
            for k, x in zip(keys, leaves, strict=True)
        ],  # fmt: skip
    )


def test_permuting_the_sensors_permutes_the_scores():
    """Listing the sensors in another order (scenario and channel alike) permutes the
    tokens and the actor's scores the same way."""
    s = paper_scenario(num_sensors=9, B_max=45e3)
    state = _visited_state(s, seed=1)
    order = np.random.default_rng(0).permutation(s.num_sensors)
    params = _random_actor(jax.random.key(2))
    base = _scores(params, _tokens_of(state, s))
    perm = _scores(params, _tokens_of(state.replace(h2=state.h2[order]), _permuted(s, order)))
    assert float(jnp.std(base)) > 1e-2  # the scores differ between sensors
    np.testing.assert_allclose(perm, base[order], rtol=1e-5, atol=1e-6)


def test_one_set_of_weights_serves_any_number_of_sensors():
    """The same parameters allocate for K = 1, 4, 23 (batched observations too): shares
    on the simplex, one per sensor, and a faded sensor (|h|² = 0, read at the
    observation's −100 dB floor) is worth nothing."""
    params = _random_actor(jax.random.key(4))
    for K in (1, 4, 23):
        s = paper_scenario(num_sensors=K, B_max=5e3 * K)
        states = _resets(jax.random.split(jax.random.key(K), 3), s)
        toks = _tokens_of(states, s)
        assert toks.sensors.shape == (3, K, tokens.NUM_FEATURES)
        shares = action_to_bandwidth(jnp.tanh(_scores(params, toks)), 1.0)
        assert shares.shape == (3, K)
        np.testing.assert_allclose(jnp.sum(shares, axis=-1), 1.0, rtol=1e-5)
    faded = states.replace(h2=states.h2.at[:, 0].set(0.0))
    silent = _tokens_of(faded, s)
    np.testing.assert_allclose(silent.sensors[:, 0, 2 : 2 + len(tokens.SHARES)], 0.0, atol=1e-9)
    assert np.all(np.isfinite(np.asarray(silent.sensors)))


def test_token_config_is_checked_and_needs_the_scenario():
    """Normalisation is refused with the token network (naming the field), and its actor
    is not built without the scenario it allocates in."""
    with pytest.raises(ValueError, match=r"APGConfig.normalize_obs: must be off with network"):
        apg.APGConfig(network="tokens")
    with pytest.raises(ValueError, match=r"APGConfig.network: must be one of"):
        apg.APGConfig(network="attention")
    config = agents.make_config("apg", "tokens", total_steps=256, **TINY)
    s = paper_scenario(num_sensors=3)
    state = _init_apg(jax.random.key(0), s, config)
    with pytest.raises(ValueError, match="reads the scenario"):
        agents.make_actor(state, config)
    with pytest.raises(ValueError, match="not exportable"):
        export_actor_npz(state, config, "unused.npz")
    obs = jax.jit(env.reset)(jax.random.key(1), s)[1]
    actor = agents.make_actor(state, config, s)
    # one compiled program for both (op by op, the token network takes seconds)
    got, want = jax.jit(
        lambda obs: (actor(obs), apg.policy_action(apg.policy_params(state), obs, config, s))
    )(obs)
    np.testing.assert_allclose(got, want)


@pytest.fixture(scope="module")
def trained_at_six():
    """A tiny-budget token APG agent at K = 6 (5 kHz per sensor)."""
    s = paper_scenario(num_sensors=6, B_max=30e3)
    config = agents.make_config("apg", "tokens", total_steps=40 * 256, learning_rate=3e-3,
                                **TINY)  # fmt: skip
    state, metrics = agents.train(jax.random.key(0), s, config, agents.FAST_COMPILE)
    return config, state, metrics


@pytest.mark.slow  # trains an agent (compiles the token trainer)
def test_trained_at_one_k_beats_equal_at_another(trained_at_six):
    """Trained at K = 6 on 10240 env steps, the token actor beats the equal split at
    K = 6 and, unchanged, at K = 12 (same budget per sensor; 300 paired episodes)."""
    config, state, metrics = trained_at_six
    assert np.all(np.isfinite(np.asarray(metrics["expected_cost"])))
    key = jax.random.key(21)
    for K in (6, 12):
        s = paper_scenario(num_sensors=K, B_max=5e3 * K)
        mine = evaluate(s, agents.as_scheme(state, config, "tokens"), key, 300)
        diff = paired_difference(mine, evaluate(s, "equal", key, 300))
        assert diff.diff_mean + diff.diff_ci95 < 0, (K, diff)


@pytest.mark.slow  # uses the trained agent of the test above
def test_online_allocator_serves_a_token_actor_at_a_new_k(trained_at_six):
    """The hub's online loop runs the K = 6 token actor in a K = 9 scenario: shares of
    its B_max, one per sensor, equal to the scheme's allocation."""
    config, state, _ = trained_at_six
    s = paper_scenario(num_sensors=9, B_max=45e3)
    hub = OnlineAllocator(state, config, s)
    h2 = np.asarray(env.reset(jax.random.key(3), s)[0].h2)
    B = hub.allocate(h2)
    assert B.shape == (9,)
    np.testing.assert_allclose(B.sum(), 45e3, rtol=1e-5)
    twin = env.reset(jax.random.key(3), s)[0]
    want = agents.as_scheme(state, config).scheme(jax.random.key(0), twin, s)
    np.testing.assert_allclose(B, want, rtol=1e-5)


@pytest.mark.slow  # ~4 s; the token network's equivariance: the APG actor's fast test
def test_ppo_token_network_is_equivariant_with_one_log_std():
    """PPO's token actor-critic: permuting the sensors permutes the means and leaves the
    value unchanged; one log-std parameter, broadcast to every sensor, at K = 5 and 11."""
    s = paper_scenario(num_sensors=11, B_max=55e3)
    state = _visited_state(s, seed=2)
    params = _init_params(jax.random.key(0), "tokens", (0, 0, 0), 0, 16)
    assert params["params"]["log_std"].shape == ()
    order = np.random.default_rng(1).permutation(s.num_sensors)
    s_perm = _permuted(s, order)

    @jax.jit
    def run(scenario, env_state):
        return networks.apply(params, _tokens_of(env_state, scenario), "tokens", 0, 16)

    mean, log_std, value = run(s, state)
    mean_p, _, value_p = run(s_perm, state.replace(h2=state.h2[order]))
    assert mean.shape == log_std.shape == (11,) and value.shape == ()
    np.testing.assert_allclose(mean_p, mean[order], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(value_p, value, rtol=1e-5)
    with pytest.raises(ValueError, match=r"PPOConfig.normalize_obs: must be off with network"):
        agents.make_config("ppo", "tuned", network="tokens")


@pytest.mark.slow  # compiles the PPO trainer with the token network
def test_ppo_trains_a_token_policy_that_allocates_at_another_k():
    """PPO (preset tokens) on a tiny budget at K = 4: finite metrics, and the same
    weights allocate at K = 9 (shares on the simplex, a finite evaluation)."""
    config = agents.make_config("ppo", "tokens", total_steps=4 * 512, num_steps=128,
                                num_envs=4, minibatch_size=128, epochs=2, hidden=16)  # fmt: skip
    state, metrics = agents.train(jax.random.key(0), paper_scenario(num_sensors=4, B_max=20e3),
                                  config, agents.FAST_COMPILE)  # fmt: skip
    assert np.all(np.isfinite(np.asarray(metrics["value_loss"])))
    s9 = paper_scenario(num_sensors=9, B_max=45e3)
    B = agents.as_scheme(state, config).scheme(jax.random.key(1), _visited_state(s9), s9)
    assert B.shape == (9,)
    np.testing.assert_allclose(float(jnp.sum(B)), 45e3, rtol=1e-5)
    result = evaluate(s9, agents.as_scheme(state, config, "ppo_tokens"), jax.random.key(2), 8)
    assert np.isfinite(result.cost_mean)
