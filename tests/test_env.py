"""The SC3 environment (sc3jax.loop.env): the LQG expected-cost identity by Monte Carlo, reset
distribution, silent sensors, termination / truncation, batching. The action maps and
auto-reset wrappers are in tests/test_wrappers.py."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax.loop import channel, env, wrappers
from sc3jax.loop.scenario import paper_scenario


@pytest.fixture(scope="module")
def scen():
    return paper_scenario()


#: one compiled cycle, shared by the tests below (the scenario is an argument, not a constant)
_step = jax.jit(env.step_bandwidth)
_reset = jax.jit(env.reset)
_posterior_cov = jax.jit(env.posterior_cov)
_link_precision = jax.jit(env.link_precision)
#: the trainers' step: allocation action map and auto-reset around env.step_bandwidth
_step_autoreset = wrappers.agent_step("allocation", auto_reset=True)


def _equal(s):
    return jnp.full(s.num_sensors, s.B_max / s.num_sensors)


def _sensing(state, s):
    """An allocation that uses the twin's prior P (B_k ∝ c_k^T P c_k / σ_w,k^2)."""
    w = jnp.einsum("kn,nm,km->k", s.C, state.P, s.C) / s.sigma_w2
    return w / w.sum() * s.B_max


# --------------------------------------------------------------------------- cost identity


@pytest.mark.parametrize(
    "B_max,mode,alloc,episodes",
    [
        (100e3, "innovation", "equal", 8192),
        pytest.param(100e3, "second_moment", "sensing", 4096, marks=pytest.mark.slow),
    ],
)
def test_expected_cost_identity_monte_carlo(B_max, mode, alloc, episodes):
    """model §1: E[Σ c_t] + E[x_{N+1}^T S x_{N+1}] = tr(S P1) + N tr(S V) + Σ_t E[tr(M P_t)]."""
    s = paper_scenario(B_max=B_max, signal_variance=mode)
    N = 40

    def episode(key):
        k0, k = jax.random.split(key)
        state, _ = env.reset(k0, s)

        def body(state, key):
            B = _equal(s) if alloc == "equal" else _sensing(state, s)
            state, _, _, _, info = env.step_bandwidth(key, state, B, s)
            return state, (info["cost"], info["expected_cost"])

        state, (c, ec) = jax.lax.scan(body, state, jax.random.split(k, N))
        return c.sum() + state.x @ s.S @ state.x - ec.sum()

    keys = jax.random.split(jax.random.key(2024), episodes)
    d = np.asarray(jax.jit(jax.vmap(episode))(keys), np.float64)
    assert np.all(np.isfinite(d))
    S, P1, V = (np.asarray(a, np.float64) for a in (s.S, s.P1, s.V))
    target = np.trace(S @ P1) + N * np.trace(S @ V)
    se = d.std(ddof=1) / math.sqrt(episodes)
    assert abs(d.mean() - target) < 4 * se, (d.mean(), target, se)
    assert se < 0.02 * target  # power: an error of a few % in Σ tr(M P_t) would show


def test_cost_split_and_expected_cost(scen):
    s = scen
    state, _ = _reset(jax.random.key(0), s)
    B = _equal(s)
    new, _, reward, _, info = _step(jax.random.key(1), state, B, s)
    x = np.asarray(state.x, np.float64)
    Q = np.asarray(s.Q, np.float64)
    assert float(info["state_cost"]) == pytest.approx(x @ Q @ x, rel=1e-5)
    assert float(info["cost"]) == pytest.approx(
        float(info["state_cost"]) + float(info["input_cost"]), rel=1e-6
    )
    assert float(reward) == -float(info["cost"])
    P_post = np.asarray(_posterior_cov(B, state, s), np.float64)
    M = np.asarray(s.M, np.float64)
    assert float(info["expected_cost"]) == pytest.approx(np.trace(M @ P_post), rel=1e-5)
    # the prior of the next cycle is the predicted posterior
    Phi, V = np.asarray(s.Phi, np.float64), np.asarray(s.V, np.float64)
    np.testing.assert_allclose(new.P, Phi @ P_post @ Phi.T + V, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(info["bandwidth"], B)
    assert int(new.t) == 1


# --------------------------------------------------------------------------- reset


def test_reset_distribution(scen):
    n_draws = 20000
    keys = jax.random.split(jax.random.key(5), n_draws)
    states, obs = jax.jit(jax.vmap(env.reset, (0, None)))(keys, scen)
    x = np.asarray(states.x, np.float64)
    P1 = np.asarray(scen.P1, np.float64)
    # mean 0 and covariance P1, entrywise within 5 standard errors
    sd = np.sqrt(np.diag(P1) / n_draws)
    assert np.all(np.abs(x.mean(0)) < 5 * sd)
    cov = x.T @ x / n_draws
    se = np.sqrt((np.outer(np.diag(P1), np.diag(P1)) + P1**2) / n_draws)
    assert np.all(np.abs(cov - P1) < 5 * se), (cov, P1)
    assert np.all(np.asarray(states.xhat) == 0)
    np.testing.assert_array_equal(np.asarray(states.P[0]), np.asarray(scen.P1))
    np.testing.assert_array_equal(np.asarray(states.P[-1]), np.asarray(scen.P1))
    assert np.all(np.asarray(states.t) == 0) and not np.any(np.asarray(states.diverged))
    assert np.all(np.asarray(states.unstable_count) == 0)
    # fresh channel draw: |h|²/g ~ Exp(1)
    s_ratio = np.asarray(states.h2, np.float64) / np.asarray(scen.g, np.float64)
    assert abs(s_ratio.mean() - 1) < 5 / math.sqrt(s_ratio.size)
    # observation groups have the documented sizes
    K, n, ncov = env.observation_sizes(scen)
    assert obs.channel.shape == (n_draws, K) and obs.xhat.shape == (n_draws, n)
    assert obs.cov.shape == (n_draws, ncov) and ncov == n * (n + 1) // 2


def test_observation_encoding(scen):
    state, obs = _reset(jax.random.key(3), scen)
    K = scen.num_sensors
    snr = np.asarray(state.h2, np.float64) * 0.1 * K / (float(scen.B_max) * float(scen.N0))
    np.testing.assert_allclose(obs.channel, 10 * np.log10(snr) / 20, rtol=1e-4, atol=1e-5)
    iu = np.triu_indices(scen.num_states)
    Pu = np.asarray(scen.P1, np.float64)[iu]
    np.testing.assert_allclose(obs.cov, np.sign(Pu) * np.log1p(np.abs(Pu)), rtol=1e-5)


# --------------------------------------------------------------------------- silent sensor


def _ref_posterior(P, C, pi):
    """Textbook update in NumPy with only the sensors that have π_k > 0."""
    keep = pi > 0
    Ck, W = C[keep], np.diag(1 / pi[keep])
    Kt = P @ Ck.T @ np.linalg.inv(Ck @ P @ Ck.T + W)
    return (np.eye(P.shape[0]) - Kt @ Ck) @ P


@pytest.mark.parametrize("k", [0, 3])
def test_zero_bandwidth_sensor_is_ignored(k):
    s = paper_scenario(B_max=80e3)
    state, _ = _reset(jax.random.key(11), s)
    # a few cycles so that xhat and P are generic
    for i in range(3):
        state = _step(jax.random.key(20 + i), state, _equal(s), s)[0]
    K = s.num_sensors
    B = jnp.where(jnp.arange(K) == k, 0.0, s.B_max / (K - 1))
    D, pi = _link_precision(B, state, s)
    assert float(D[k]) == 0.0 and float(pi[k]) == 0.0
    assert np.all(np.asarray(pi)[np.arange(K) != k] > 0)
    # the rate at B_k = 0 is exactly zero
    rate = channel.fbl_rate(B, state.h2, s.p, s.N0, s.T, s.eps)
    assert float(rate[k]) == 0.0
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    P_ref = _ref_posterior(f64(state.P), f64(s.C), f64(pi))
    tol = dict(rtol=1e-4, atol=1e-5 * np.abs(P_ref).max())
    np.testing.assert_allclose(_posterior_cov(B, state, s), P_ref, **tol)
    key = jax.random.key(99)
    new, _, _, _, info = _step(key, state, B, s)
    assert float(info["throughput"][k]) == 0.0
    P_next = f64(s.Phi) @ P_ref @ f64(s.Phi).T + f64(s.V)
    np.testing.assert_allclose(new.P, P_next, rtol=1e-4, atol=1e-5 * np.abs(P_next).max())
    # the silent sensor's reading has no influence: move the true state along c_k only
    # (C = I: the other sensors do not see that coordinate) — the estimate is unchanged
    moved = state.replace(x=state.x.at[k].add(1e3))
    new_moved = _step(key, moved, B, s)[0]
    np.testing.assert_array_equal(new_moved.xhat, new.xhat)
    np.testing.assert_array_equal(new_moved.P, new.P)
    # ... while with bandwidth it does
    new_bw = _step(key, state, _equal(s), s)[0]
    moved_bw = _step(key, moved, _equal(s), s)[0]
    assert not np.allclose(new_bw.xhat, moved_bw.xhat)


def test_all_zero_bandwidth_is_finite(scen):
    state, _ = _reset(jax.random.key(0), scen)
    new, obs, r, _, info = _step(jax.random.key(1), state, jnp.zeros(4), scen)
    for leaf in jax.tree.leaves((new, obs, r, info)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_allclose(_posterior_cov(jnp.zeros(4), state, scen), state.P, rtol=1e-6)


# --------------------------------------------------------------------------- episode rules


@jax.jit
def _rollout(keys, s):
    """Equal-allocation episodes of `s.horizon` cycles without reset; per-cycle flags."""

    def episode(key):
        k0, k = jax.random.split(key)
        state, _ = env.reset(k0, s)

        def body(state, key):
            state, _, r, done, info = env.step_bandwidth(key, state, _equal(s), s)
            out = (info["cost"], info["terminated"], info["truncated"], done, state.diverged)
            return state, out + (state.unstable_count, state.t)

        return jax.lax.scan(body, state, jax.random.split(k, s.horizon))[1]

    return jax.vmap(episode)(keys)


def _run(B_max, seed, num_episodes=256):
    s = paper_scenario(B_max=B_max)
    out = _rollout(jax.random.split(jax.random.key(seed), num_episodes), s)
    return s, [np.asarray(a) for a in out]


def test_termination_rule():
    s, (cost, term, trunc, done, div, count, t) = _run(10e3, 0)
    assert term.any(axis=1).mean() > 0.5  # at 10 kHz most episodes diverge (model §2)
    # terminated exactly when the last `unstable_steps` costs all exceed the threshold
    over = cost > float(s.cost_threshold)
    run = np.zeros_like(over[:, 0], dtype=int)
    expected_term = np.zeros_like(over)
    for i in range(over.shape[1]):
        run = np.where(over[:, i], run + 1, 0)
        expected_term[:, i] = run >= s.unstable_steps
        np.testing.assert_array_equal(count[:, i], run)
    np.testing.assert_array_equal(term, expected_term)
    # diverged is the running OR of terminated
    np.testing.assert_array_equal(div, np.logical_or.accumulate(term, axis=1))
    np.testing.assert_array_equal(done, term | trunc)
    assert not np.any(term & trunc)
    np.testing.assert_array_equal(t[:, -1], s.horizon)


def test_diverged_is_sticky():
    """Once set, `diverged` survives cycles whose cost is back below the threshold."""
    s = paper_scenario(B_max=200e3)
    state, _ = _reset(jax.random.key(0), s)
    state = state.replace(x=jnp.zeros(4), xhat=jnp.zeros(4), P=0.01 * jnp.eye(4),
                          unstable_count=jnp.asarray(5, jnp.int32),
                          diverged=jnp.asarray(True))  # fmt: skip
    for i in range(3):
        state, _, _, done, info = _step(jax.random.key(i), state, _equal(s), s)
        assert float(info["cost"]) < float(s.cost_threshold)
        assert not bool(info["terminated"]) and not bool(done)
        assert bool(state.diverged) and int(state.unstable_count) == 0
    # and a fresh state that has not diverged stays clear at low cost
    fresh = state.replace(diverged=jnp.asarray(False))
    assert not bool(_step(jax.random.key(9), fresh, _equal(s), s)[0].diverged)


def test_truncation_at_horizon():
    s, (cost, term, trunc, done, div, count, t) = _run(100e3, 1)
    assert term.mean() < 0.01  # at 100 kHz termination is rare
    np.testing.assert_array_equal(trunc[:, -1], ~term[:, -1])
    assert not trunc[:, :-1].any()
    np.testing.assert_array_equal(done[:, :-1], term[:, :-1])
    assert np.all(done[:, -1])
    np.testing.assert_array_equal(t[0], np.arange(1, s.horizon + 1))


# --------------------------------------------------------------------------- batching


def test_vmapped_4096_envs_finite(scen):
    n_env = 4096
    keys = jax.random.split(jax.random.key(0), n_env)
    states, obs = jax.jit(jax.vmap(env.reset, (0, None)))(keys, scen)

    @jax.jit
    def run(states, key):
        def body(states, key):
            ka, ks = jax.random.split(key)
            actions = 1.5 * jax.random.normal(ka, (n_env, scen.num_sensors))
            out = jax.vmap(_step_autoreset, (0, 0, 0, None))(
                jax.random.split(ks, n_env), states, actions, scen
            )
            return out[0], out[1:]

        return jax.lax.scan(body, states, jax.random.split(key, 5))

    states, (obs, r, done, info) = run(states, jax.random.key(1))
    assert r.shape == (5, n_env)
    for leaf in jax.tree.leaves((states, obs, r, info)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_allclose(np.asarray(info["bandwidth"]).sum(-1), float(scen.B_max), rtol=1e-5)


# --------------------------------------------------------------------------- signal variance


def test_signal_variance_modes(x64):
    innov = paper_scenario(C=np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0.5, 0.5, 0, 0],
                                       [0, 0, 1, -1]]))  # fmt: skip
    second = innov.replace(signal_variance="second_moment")
    rng = np.random.default_rng(0)
    H = rng.standard_normal((4, 4))
    P = H @ H.T
    xhat = np.array([0.5, -2.0, 1.0, 1.0])  # c_4^T xhat = 0
    st = env.EnvState(
        x=jnp.zeros(4), xhat=jnp.asarray(xhat), P=jnp.asarray(P), h2=innov.g,
        t=jnp.zeros((), jnp.int32), unstable_count=jnp.zeros((), jnp.int32),
        diverged=jnp.zeros((), bool),
    )  # fmt: skip
    C, sw = np.asarray(innov.C), np.asarray(innov.sigma_w2)
    v_innov = np.asarray(env.signal_variance(st.xhat, st.P, innov))
    v_second = np.asarray(env.signal_variance(st.xhat, st.P, second))
    np.testing.assert_allclose(v_innov, np.einsum("kn,nm,km->k", C, P, C) + sw, rtol=1e-12)
    np.testing.assert_allclose(v_second, v_innov + (C @ xhat) ** 2, rtol=1e-12)
    assert np.all(v_second[:3] > v_innov[:3])
    assert v_second[3] == pytest.approx(v_innov[3], rel=1e-12)
    # with x̂ = 0 the modes agree
    zero = jnp.zeros(4)
    np.testing.assert_allclose(
        env.signal_variance(zero, st.P, second), env.signal_variance(zero, st.P, innov)
    )
    # a larger σ_y² means less precision for the same throughput
    B = _equal(innov)
    _, pi_innov = env.link_precision(B, st, innov)
    _, pi_second = env.link_precision(B, st, second)
    assert np.all(np.asarray(pi_second)[:3] < np.asarray(pi_innov)[:3])


def test_cov_sqrt(x64):
    rng = np.random.default_rng(4)
    H = rng.standard_normal((4, 2))
    A = H @ H.T  # singular PSD
    L = np.asarray(env.cov_sqrt(jnp.asarray(A)))
    np.testing.assert_allclose(L @ L.T, A, atol=1e-12)
    assert np.all(np.isfinite(L))


def test_gradient_through_step_is_finite_below_onset():
    """A sensor with a tiny bandwidth below its rate onset (π = 0) must give finite
    gradients (no 0·∞ from √π): the loop is used with analytic policy gradients."""
    s = paper_scenario()
    st, _ = _reset(jax.random.PRNGKey(0), s)

    @jax.jit
    def grad(a):
        return jax.grad(lambda a: wrappers.step(jax.random.PRNGKey(1), st, a, s)[2])(a)

    for a in ([-0.999, 0.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.3, -0.2, 0.9, -0.99999]):
        assert np.all(np.isfinite(grad(jnp.asarray(a))))
