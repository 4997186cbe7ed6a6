"""The planners (model §3.8 `mpc`, §3.9 `prescient`) and their shared pieces
(`schemes.planning`, `schemes.episode`): the covariance recursion against the filter,
gradients against finite differences, mpc against greedy, the bound against every start,
the replay through the environment, the channels read from the keys, the family names."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import agents, schemes
from sc3jax.evaluation import evaluate, evaluate_many, paired_difference
from sc3jax.evaluation.evaluate import _evaluate_jit, episode_metrics, rollout
from sc3jax.evaluation.sweep import Grid, run_sweep
from sc3jax.loop import control, env
from sc3jax.loop.scenario import paper_scenario
from sc3jax.schemes import planning
from sc3jax.schemes.episode import channel_sequence, run_episode
from sc3jax.schemes.greedy import expected_cost_fn, greedy
from sc3jax.schemes.mpc import MPC
from sc3jax.schemes.prescient import Prescient, prescient_scheme


def _two_sensors(**fields):
    """The paper system seen by its first two sensors (smaller programs: faster compiles)."""
    base = paper_scenario()
    return paper_scenario(C=np.asarray(base.C)[:2], sigma_w2=np.asarray(base.sigma_w2)[:2],
                          g=np.asarray(base.g)[:2], p=np.asarray(base.p)[:2], **fields)  # fmt: skip


def _states(key, s, n, steps=3):
    """States after a reset and a few equal-allocation cycles, one per key."""

    def one(k):
        k_reset, *ks = jax.random.split(k, steps + 1)
        state, _ = env.reset(k_reset, s)
        for kk in ks:
            B = jnp.full((s.num_sensors,), s.B_max / s.num_sensors)
            state, *_ = env.step_bandwidth(kk, state, B, s)
        return state

    return jax.vmap(one)(jax.random.split(key, n))


# --------------------------------------------------------------------------- planning


@pytest.mark.slow  # float64 compilations of the recursion and the filter (planning: mpc's tests)
def test_posterior_matches_the_filter_and_is_finite_for_silent_sensors(x64):
    s = paper_scenario(B_max=50e3)
    states = _states(jax.random.PRNGKey(0), s, 16)
    B = jax.random.dirichlet(jax.random.PRNGKey(1), jnp.ones(4), (16,)) * s.B_max
    B = B.at[:4, 0].set(0.0).at[4:8, :2].set(0.0)  # silent sensors
    got = jax.vmap(lambda st, b: planning.posterior(st.P, st.xhat, st.h2, b, s))(states, B)
    want = jax.vmap(lambda st, b: env.posterior_cov(b, st, s))(states, B)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    # with no bandwidth at all the posterior is the prior
    none = jax.vmap(lambda st: planning.posterior(st.P, st.xhat, st.h2, jnp.zeros(4), s))(states)
    np.testing.assert_allclose(none, states.P, rtol=1e-12)


def _joseph_posterior(B, state, s):
    """The innovation form's P_t (K×K gain, Joseph form) at any K: the reference."""
    _, pi = env.link_precision(B, state, s)
    return control._joseph(state.P, *control.kalman_gain_whitened(state.P, s.C, pi))


@pytest.mark.slow  # float64 compilation of the n x n form and its gradient
@pytest.mark.parametrize("size", ["k10", "K12"])  # K×K loop; n×n information form
def test_posterior_above_the_unrolled_size_matches_the_filter_and_its_gradient(x64, size):
    if size == "k10":
        s = paper_scenario(system="k10", B_max=75e3)
    else:
        s = paper_scenario(num_sensors=12, B_max=120e3)
    assert s.num_sensors > control.MAX_UNROLLED_SENSORS  # the Gauss–Jordan loop
    assert control.use_information_form(s.C) == (size == "K12")
    K = s.num_sensors
    states = _states(jax.random.PRNGKey(8), s, 6)
    B = jax.random.dirichlet(jax.random.PRNGKey(9), jnp.ones(K), (6,)) * s.B_max
    B = B.at[:3, :4].set(0.0)
    got = jax.vmap(lambda st, b: planning.posterior(st.P, st.xhat, st.h2, b, s))(states, B)
    want = jax.vmap(lambda st, b: _joseph_posterior(b, st, s))(states, B)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    state = jax.tree.map(lambda a: a[0], states)

    def f(b):
        return planning.expected_cost(planning.posterior(state.P, state.xhat, state.h2, b, s), s)

    direction = jax.random.normal(jax.random.PRNGKey(10), (K,), jnp.float64)
    h = 1e-3 * float(s.B_max) / 10
    fd = (f(B[4] + h * direction) - f(B[4] - h * direction)) / (2 * h)
    np.testing.assert_allclose(jnp.sum(jax.grad(f)(B[4]) * direction), fd, rtol=1e-5)


@pytest.mark.slow  # float64 gradient of a 6-cycle sequence cost
@pytest.mark.parametrize("K", [4, 9])  # 9 > n: through the information form's factors
def test_sequence_cost_gradient_matches_finite_differences(x64, K):
    s = paper_scenario(num_sensors=K, B_max=10e3 * K, horizon=6)
    key = jax.random.PRNGKey(2)
    h2 = s.g * jax.random.exponential(key, (6, K), jnp.float64)
    W = jax.random.dirichlet(jax.random.PRNGKey(3), jnp.ones(K), (6,))
    peaks = jax.vmap(lambda h: schemes.rates.peak_bandwidth(h, s))(h2)

    def f(W):
        B = planning.share_bandwidth(W, peaks, s.B_max)
        return planning.sequence_cost(B, h2, s.P1, jnp.zeros(4), s)[0]

    g = jax.grad(f)(W)
    direction = jax.random.normal(jax.random.PRNGKey(4), W.shape, jnp.float64)
    h = 1e-6
    fd = (f(W + h * direction) - f(W - h * direction)) / (2 * h)
    np.testing.assert_allclose(jnp.sum(g * direction), fd, rtol=1e-5)
    # a silent sensor (share 0) gives a finite gradient, zero for that sensor
    g0 = jax.grad(f)(W.at[:, 1].set(0.0))
    assert np.all(np.isfinite(g0)) and np.all(g0[:, 1] == 0)


@pytest.mark.slow  # float64 compilations of the sequence cost and greedy's objective
def test_sequence_cost_of_one_cycle_is_greedys_objective(x64):
    s = paper_scenario(B_max=50e3)
    states = _states(jax.random.PRNGKey(5), s, 8)
    B = jax.random.dirichlet(jax.random.PRNGKey(6), jnp.ones(4), (8,)) * s.B_max

    def both(state, b):
        one = planning.sequence_cost(b[None], state.h2[None], state.P, state.xhat, s)[0]
        return one, expected_cost_fn(state, s)[0](b[None])[0]

    one, ref = jax.vmap(both)(states, B)
    np.testing.assert_allclose(one, ref, rtol=1e-9)


def test_mirror_descent_never_increases_a_start():
    def value_and_grad(W):  # a convex quadratic on each row
        target = jnp.asarray([0.7, 0.2, 0.1])
        return jnp.sum((W - target) ** 2, axis=(1, 2)), 2 * (W - target)

    W0 = jax.random.dirichlet(jax.random.PRNGKey(7), jnp.ones(3), (5, 2))
    W, f = planning.mirror_descent(value_and_grad, W0, 30)
    f0 = value_and_grad(W0)[0]
    assert np.all(f <= f0) and np.all(f < 1e-3)
    np.testing.assert_allclose(W.sum(-1), 1.0, rtol=1e-6)


# --------------------------------------------------------------------------- mpc

#: One compiled batched plan per mpc setting (paper scenario traced).
_PLAN = jax.jit(
    lambda mpc, keys, states, s: jax.vmap(mpc.plan, in_axes=(0, 0, None))(keys, states, s),
    static_argnums=0,
)


@pytest.fixture(scope="module")
def mpc_states():
    s = _two_sensors(B_max=20e3)
    return (
        s,
        _states(jax.random.PRNGKey(8), s, 24, steps=4),
        jax.random.split(jax.random.PRNGKey(9), 24),
    )


@pytest.mark.slow  # compiles a batched mpc plan and greedy (mpc: test_schemes' one-sensor case)
def test_mpc_with_horizon_one_is_greedy(mpc_states):
    s, states, keys = mpc_states
    B, f, f_greedy = _PLAN(MPC(horizon=1), keys, states, s)
    B_greedy = jax.vmap(greedy, in_axes=(0, 0, None))(keys, states, s)
    f_ref = jax.vmap(lambda st, b: expected_cost_fn(st, s)[0](b[None])[0])(states, B_greedy)
    # its objective is greedy's, and it starts from greedy's answer: never worse, and no
    # better than greedy's own search tolerance
    np.testing.assert_allclose(f, f_ref, rtol=2e-3)
    assert np.all(f <= f_ref * (1 + 1e-5))
    assert np.all(np.asarray(B).sum(-1) <= s.B_max * (1 + 1e-5)) and np.all(np.asarray(B) >= 0)


@pytest.mark.slow  # its own compilation of a 3-cycle, 2-path plan on the 4-sensor system
def test_mpc_never_worse_than_its_greedy_start_and_meets_the_budget():
    s = paper_scenario(B_max=50e3)
    states = _states(jax.random.PRNGKey(8), s, 24, steps=4)
    keys = jax.random.split(jax.random.PRNGKey(9), 24)
    B, f, f_greedy = _PLAN(MPC(horizon=3, paths=2), keys, states, s)
    assert np.all(np.isfinite(f)) and np.all(f <= f_greedy * (1 + 1e-6))
    assert np.mean(f < f_greedy * (1 - 1e-4)) > 0.25  # the lookahead changes decisions
    B = np.asarray(B, np.float64)
    assert np.all(B >= 0) and np.all(B.sum(-1) <= float(s.B_max) * (1 + 1e-5))


# --------------------------------------------------------------------------- episodes


@pytest.mark.slow  # compiles three episodes (the episode runner: every evaluation)
def test_channel_sequence_is_the_one_the_environment_draws():
    s = paper_scenario(B_max=50e3, horizon=12)
    for seed in range(3):
        key = jax.random.PRNGKey(seed)
        _, info = run_episode(key, s, schemes.get_scheme("sensing"))
        np.testing.assert_array_equal(channel_sequence(key, s), info["h2"])


# --------------------------------------------------------------------------- prescient

SHORT = 10  # cycles: the bound's tests plan short episodes


@pytest.fixture(scope="module")
def agent():
    """A briefly trained PPO agent on the 30 kHz short-episode scenario (a start scheme)."""
    s = paper_scenario(B_max=30e3, horizon=SHORT)
    config = agents.make_config("ppo", "tuned", total_steps=2048, num_envs=8, num_steps=32,
                                minibatch_size=128, epochs=2)  # fmt: skip
    state, _ = agents.train(jax.random.key(0), s, config, agents.FAST_COMPILE)
    return agents.as_scheme(state, config, name="drl")


@pytest.mark.slow  # trains an agent and compiles a plan with greedy, mpc and agent starts
@pytest.mark.parametrize("B_max", [30e3, 50e3])
def test_prescient_is_below_every_start_on_every_episode(B_max, agent):
    s = paper_scenario(B_max=B_max, horizon=SHORT)
    bound = Prescient(starts=("greedy", "mpc"), iterations=30, descents=3)
    keys = jax.random.split(jax.random.PRNGKey(10), 12)
    B, f, f_starts = jax.jit(jax.vmap(bound.plan, in_axes=(None, 0, None)))((agent,), keys, s)
    assert f_starts.shape == (12, 3)  # greedy, mpc, the agent
    assert np.all(np.isfinite(f)) and np.all(f <= f_starts.min(axis=1) * (1 + 1e-6))
    B = np.asarray(B, np.float64)
    assert B.shape == (12, SHORT, 4)
    assert np.all(B >= 0) and np.all(B.sum(-1) <= float(s.B_max) * (1 + 1e-5))
    # and each start's objective is the mean expected cost that scheme gets in evaluation
    scheme = schemes.get_scheme("greedy")
    exp = jax.vmap(lambda k: rollout(k, s, scheme)["expected_cost"])(keys)
    np.testing.assert_allclose(f_starts[:, 0] / SHORT, exp, rtol=2e-4)


def test_prescient_plan_is_below_its_start_and_meets_the_budget():
    """The bound's mirror descent from the equal allocation, on a tiny case (a 4-cycle
    plan on two sensors): never above its start on any episode, within the budget."""
    s = _two_sensors(B_max=15e3, horizon=4)
    bound = Prescient(starts=("equal",), iterations=3, descents=1)
    keys = jax.random.split(jax.random.PRNGKey(12), 4)
    B, f, f_starts = jax.jit(jax.vmap(bound.plan, in_axes=(None, 0, None)))((), keys, s)
    assert f_starts.shape == (4, 1) and np.all(np.isfinite(f))
    assert np.all(f <= f_starts[:, 0] * (1 + 1e-6)) and np.any(f < f_starts[:, 0] * (1 - 1e-3))
    B = np.asarray(B, np.float64)
    assert B.shape == (4, 4, 2) and np.all(B >= 0)
    assert np.all(B.sum(-1) <= float(s.B_max) * (1 + 1e-5))


@pytest.mark.slow  # compiles a bound's plan, its evaluation and the replay
def test_prescient_replay_reproduces_its_objective():
    s = _two_sensors(B_max=15e3, horizon=SHORT)
    bound = prescient_scheme(starts=("equal",), iterations=20, descents=2)
    key = jax.random.PRNGKey(11)
    keys = jax.random.split(key, 8)
    _, f, _ = jax.vmap(bound.factory.plan, in_axes=(None, 0, None))((), keys, s)
    result = evaluate(s, bound, key, episodes=8)
    # the evaluator's episode keys are split(key, episodes): the replay's expected cost is
    # the planned one (Joseph-form filter vs the planner's recursion: float32 rounding)
    exp = jax.vmap(
        lambda k: rollout(k, s, schemes.episode_scheme(bound, k, s)[0])["expected_cost"]
    )(keys)
    np.testing.assert_allclose(exp * SHORT, f, rtol=1e-4)
    np.testing.assert_allclose(result.expected_cost, np.mean(f) / SHORT, rtol=1e-4)
    equal = evaluate(s, "equal", key, episodes=8)
    assert result.expected_cost < equal.expected_cost
    d = paired_difference(result, equal)
    assert d.episodes == 8 and np.isfinite(d.diff_mean)


@pytest.mark.slow  # compiles a bound's evaluation with three starts and each start alone
def test_prescient_start_episodes_are_the_start_schemes_own_evaluation():
    s = _two_sensors(B_max=15e3, horizon=SHORT)
    extra = (schemes.bind("sensing", "x"), schemes.bind("communication", "x"))
    bound = prescient_scheme(*extra, starts=("equal",), iterations=2, descents=1)
    key = jax.random.PRNGKey(4)
    _, starts = episode_metrics(s, bound, key, 6, with_starts=True)
    assert list(starts) == ["equal", "x", "x#2"]  # a repeated name gets its position
    for name, own in (("equal", "equal"), ("x", "sensing"), ("x#2", "communication")):
        alone = episode_metrics(s, own, key, 6)
        np.testing.assert_allclose(starts[name]["cost"], alone["cost"], rtol=1e-5)
        np.testing.assert_array_equal(starts[name]["finite"], alone["finite"])


@pytest.mark.slow  # compiles a bound's evaluation with its start, and the start alone
def test_evaluate_many_takes_a_bounds_start_from_its_episodes():
    s = _two_sensors(B_max=15e3, horizon=SHORT)
    bound = prescient_scheme(starts=("equal",), iterations=2, descents=1)
    key = jax.random.PRNGKey(6)
    before = _evaluate_jit._cache_size()
    results = evaluate_many(s, ["equal", bound, "equal"], key, 6)
    assert _evaluate_jit._cache_size() == before + 1  # equal is not evaluated on its own
    assert list(results) == ["equal", "prescient"]
    alone = evaluate(s, "equal", key, 6)
    np.testing.assert_allclose(results["equal"].episode_cost, alone.episode_cost, rtol=1e-5)
    assert results["prescient"].cost_mean <= alone.cost_mean


@pytest.mark.slow  # compiles greedy and a prescient bound on the paper system
def test_sweep_reads_a_bounds_starts_from_its_episodes(tmp_path):
    grid = Grid(axes={"B_max": (30e3, 60e3)}, overrides={"horizon": SHORT})
    names = ["equal", "greedy", "prescient:mpc=0,iters=2,descents=1"]
    before = _evaluate_jit._cache_size()
    rows = run_sweep(grid, names, tmp_path, episodes=6, chunk_size=2, progress=False)
    assert _evaluate_jit._cache_size() == before + 2  # greedy is not evaluated on its own
    assert [r["scheme"] for r in rows] == [n for n in names for _ in range(2)]
    # greedy swept alone: the same points and episodes in another compiled program (the
    # bound's holds greedy as a start), so float32 rounding differs, and greedy's shares, the
    # argmin of a flat objective, move by ~sqrt(eps): 1e-4 relative in the cost on jax 0.10
    # (3.6e-5 measured on jax 0.10.2)
    alone = run_sweep(grid, ["greedy"], tmp_path / "alone", episodes=6, chunk_size=2,
                      progress=False)  # fmt: skip
    for row, own in zip([r for r in rows if r["scheme"] == "greedy"], alone, strict=True):
        np.testing.assert_allclose(row["cost_mean"], own["cost_mean"], rtol=1e-4)
        assert row["verdict"] == "ties" and row["diff_mean"] == 0.0


def test_prescient_needs_the_innovation_signal_variance():
    s = paper_scenario(B_max=40e3, horizon=SHORT, signal_variance="second_moment")
    with pytest.raises(ValueError, match="prescient: needs signal_variance='innovation'"):
        Prescient(starts=("greedy",)).plan((), jax.random.PRNGKey(0), s)


# --------------------------------------------------------------------------- family names


def test_family_members_by_name():
    m = schemes.get_scheme("mpc:H=5,S=8")
    assert isinstance(m, MPC) and (m.horizon, m.paths) == (5, 8)
    assert schemes.get_scheme("mpc:H=5,S=8") == m and hash(
        schemes.get_scheme("mpc:S=8,H=5")
    ) == hash(m)
    assert schemes.get_scheme("mpc") == MPC()
    b = schemes.bind("prescient:iters=7,mpc=0")
    assert isinstance(b.factory, Prescient) and b.name == "prescient:iters=7,mpc=0"
    assert b.factory.iterations == 7 and b.factory.starts == ("greedy",)
    assert schemes.bind("mpc:H=2").name == "mpc:H=2"


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("mpc:H=0", r"scheme mpc: H must be an integer in \[1, 40\], got '0'"),
        ("mpc:H=x", r"H must be an integer"),
        ("mpc:Q=1", r"parameter 'Q=1' is not P=value with P one of \['H', 'S', 'iters'\]"),
        ("mpc:H", r"parameter 'H' is not P=value"),
        ("prescient:mpc=2", r"scheme prescient: mpc must be an integer in \[0, 1\]"),
        ("nope:H=1", r"unknown scheme 'nope:H=1'"),
    ],
)
def test_family_errors_name_the_parameter_and_range(name, message):
    with pytest.raises(ValueError, match=message):
        schemes.get_scheme(name)
