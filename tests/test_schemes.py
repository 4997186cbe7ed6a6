"""Allocation schemes (sc3jax.schemes, model §3): feasibility of every scheme, global
optimality of `communication` against brute-force grids, `greedy` against `equal` and a 1-D
grid, and the fast expected-cost objective against `env.posterior_cov`. The registry itself
is tested in tests/test_registry.py."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import schemes
from sc3jax.loop import channel, env
from sc3jax.loop.scenario import paper_scenario
from sc3jax.schemes import baselines, greedy, rates

N_STATES = 256
N_DRAWS = 10  # channel draws against the brute force
GRID_STATES = 32  # states against the greedy grid search
N0 = 10 ** (-174 / 10) * 1e-3  # paper default, W/Hz
P_TX = 0.1  # W


@partial(jax.jit, static_argnums=(2,))
def _states(key, s, n, steps=3):
    """States after env.reset and a few equal-allocation cycles, one per random key (a
    scan: one cycle to compile, not `steps`)."""

    def cycle(state, k):
        return env.step_bandwidth(k, state, baselines.equal(k, state, s), s)[0], None

    def one(k):
        k_reset, *ks = jax.random.split(k, steps + 1)
        state, _ = env.reset(k_reset, s)
        return jax.lax.scan(cycle, state, jnp.stack(ks))[0]

    return jax.vmap(one)(jax.random.split(key, n))


#: jit + vmap of every scheme over states (scenario traced: one compilation per shape/dtype)
_BATCHED = {
    name: jax.jit(jax.vmap(fn, in_axes=(None, 0, None)))
    for name, fn in schemes.SCHEMES.items()
    if name != "prescient"  # non-causal: plans per episode (tests/test_planners.py)
}


def _run(name, states, s):
    return _BATCHED[name](jax.random.PRNGKey(0), states, s)


@jax.jit
def _trace_cost(B, states, s):
    return jax.vmap(lambda b, x: jnp.trace(s.M @ env.posterior_cov(b, x, s)))(B, states)


def _sum_rate(B, h2, s):
    return jnp.sum(channel.fbl_rate(B, h2, s.p, s.N0, s.T, s.eps), axis=-1)


@pytest.fixture(scope="module", params=[20e3, pytest.param(50e3, marks=pytest.mark.slow)],
                ids=["20kHz", "50kHz"])  # fmt: skip
def batch(request):
    s = paper_scenario(B_max=request.param)
    return s, _states(jax.random.PRNGKey(int(request.param)), s, N_STATES)


def _small_scenario(K, B_max, g=1e-12):
    """K sensors (observing the first states of the paper system; K > 4: silent rows)."""
    return paper_scenario(
        C=np.eye(K, 4), sigma_w2=np.full(K, 0.1), g=np.broadcast_to(g, (K,)),
        p=np.full(K, P_TX), B_max=B_max,
    )  # fmt: skip


def _states_with_channels(a):
    """EnvStates (one per row of a) with channel energies a_k = |h_k|² p / N0."""
    a = jnp.atleast_2d(jnp.asarray(a))
    n, z = a.shape[0], jnp.zeros((a.shape[0], 4))
    return env.EnvState(
        x=z, xhat=z, P=jnp.broadcast_to(jnp.eye(4), (n, 4, 4)), h2=a * N0 / P_TX,
        t=jnp.zeros(n, jnp.int32), unstable_count=jnp.zeros(n, jnp.int32),
        diverged=jnp.zeros(n, bool),
    )  # fmt: skip


# ------------------------------------------------------------------------ every scheme


def test_unknown_scheme_lists_names():
    with pytest.raises(ValueError, match="equal.*sensing.*communication.*greedy.*full"):
        schemes.get_scheme("nope")


PLANNERS = ("mpc", "prescient")  # tests/test_planners.py


@pytest.mark.parametrize("name", [n for n in schemes.SCHEMES if n not in ("full", *PLANNERS)])
def test_feasible_finite_and_batched(name, batch):
    s, states = batch
    B = np.asarray(_run(name, states, s), np.float64)
    assert B.shape == (N_STATES, s.num_sensors)
    assert np.all(np.isfinite(B))
    assert np.all(B >= 0)
    assert np.all(B.sum(axis=1) <= float(s.B_max) * (1 + 1e-4))


@pytest.mark.parametrize("name", [n for n in schemes.SCHEMES if n != "prescient"])
def test_one_sensor_gets_the_whole_budget_in_every_scheme(name):
    s = _small_scenario(1, 40e3)  # the whole budget carries bits at this gain
    states = _states(jax.random.PRNGKey(3), s, 8)
    B = np.asarray(_run(name, states, s), np.float64)
    assert B.shape == (8, 1) and np.all(np.isfinite(B))
    np.testing.assert_allclose(B[:, 0], float(s.B_max), rtol=1e-5)


# ------------------------------------------------------------------------ communication


@pytest.mark.slow  # float64 compilation of the rising-branch search
def test_rate_is_concave_on_the_rising_branch(x64):
    """The method's premise (model §3.3): R is 0 up to the onset b0, then concave up to the peak
    pk (argmax on [0, B_max]), for channel energies from barely alive to very strong."""
    a = np.geomspace(2.2e4, 1e10, 40)
    state = _states_with_channels(a)
    branch = jax.jit(rates.rising_branch, static_argnums=(0, 1, 3, 4))
    rate, slope = rates.rate_fns(jax.tree.map(lambda v: v[0], state), _small_scenario(40, 1))
    for B_max in (20e3, 50e3, 200e3):
        b0, pk = (np.asarray(v) for v in branch(rate, slope, jnp.asarray(B_max), 40, jnp.float64))
        alive = b0 <= B_max
        assert alive[-30:].all()  # a ≥ 1e5: positive rates
        assert np.all(np.asarray(rate(jnp.asarray(b0 * (1 - 1e-6))))[alive] == 0)
        B = b0 + (pk - b0) * np.linspace(0, 1, 2001)[:, None]
        R = np.asarray(rate(jnp.asarray(B)))[:, alive]
        assert np.all(R.max(axis=0) <= R[-1] * (1 + 1e-12))
        grid = np.linspace(0, B_max, 20001)[:, None]
        assert np.all(np.asarray(rate(jnp.asarray(grid)))[:, alive].max(0) <= R[-1] * (1 + 1e-9))
        chord = np.diff(R, axis=0) / np.diff(B[:, alive], axis=0)
        assert np.all(np.diff(chord, axis=0) <= 1e-7 * np.abs(chord).max(axis=0)), B_max


def _brute_force(a, B_max, n):
    """max Σ R_k over a grid of the simplex Σ B ≤ B_max (last sensor: best B ≤ what is left),
    and the grid's resolution error bound Σ_k h · max |R_k'| ≈ Σ_k max |ΔR_k|."""
    s = _small_scenario(len(a), B_max)
    grid = np.linspace(0.0, B_max, n)
    R = np.stack([np.asarray(channel.fbl_rate(grid, ak * N0 / P_TX, P_TX, s.N0, s.T, s.eps))
                  for ak in a])  # fmt: skip
    best_last = np.maximum.accumulate(R[-1])
    if len(a) == 2:
        total = R[0] + best_last[::-1]
    else:
        i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        left = n - 1 - i - j
        total = np.where(left >= 0, R[0][i] + R[1][j] + best_last[np.maximum(left, 0)], -np.inf)
    return total.max(), np.abs(np.diff(R, axis=1)).max(axis=1).sum()


@pytest.mark.parametrize("K,n", [(2, 20001), (3, 801)])
@pytest.mark.slow  # float64 compilations of communication for K = 2 and 3
def test_communication_matches_brute_force(K, n, x64):
    rng = np.random.default_rng(K)
    draws = [10 ** rng.uniform(4.5, 8.5, K) for _ in range(5)]
    draws += [np.r_[3e4, 10 ** rng.uniform(5, 8, K - 1)] for _ in range(2)]  # peak < B_max
    draws += [np.r_[1e4, 10 ** rng.uniform(5, 8, K - 1)]]  # a sensor with R ≡ 0
    draws += [np.r_[4e4, 2.5e4, 1e7][:K], np.r_[2e6, 1.5e6, 1e6][:K]]  # all weak; all similar
    assert len(draws) == N_DRAWS
    states = _states_with_channels(np.array(draws))
    for B_max in (20e3, 50e3, 100e3):
        s = _small_scenario(K, B_max)
        B = _run("communication", states, s)
        value = np.asarray(_sum_rate(B, states.h2, s))
        assert np.all(np.asarray(B) >= 0)
        assert np.all(np.asarray(B.sum(axis=1)) <= B_max * (1 + 1e-12))
        for a, v, b in zip(draws, value, np.asarray(B), strict=True):
            grid_best, resolution = _brute_force(a, B_max, n)
            assert grid_best * (1 - 1e-9) <= v <= grid_best + resolution, (B_max, a, b)


def test_communication_is_stable_under_a_tiny_change_of_the_channel(batch):
    """float32, one state at a time (`lax.map`, as the online allocator runs it): a 1e-6
    relative change of every |h_k|² changes the optimum's sum rate by less than 1e-5
    relative, whichever of the two allocations is scored on whichever channel. With the
    first slope knot at the onset itself (where R is rounding noise and the clamp's tie
    halves R'), 27 of these 256 states at K = 3, 20 kHz lost up to 4 %."""
    s, states = batch
    moved = states.replace(h2=states.h2 * (1 + 1e-6))
    allocate = jax.jit(
        lambda states: jax.lax.map(
            partial(schemes.SCHEMES["communication"], jax.random.key(0), scenario=s), states
        )
    )
    B, B_moved = allocate(states), allocate(moved)
    for h2 in (states.h2, moved.h2):
        rate, rate_moved = (np.asarray(_sum_rate(b, h2, s)) for b in (B, B_moved))
        np.testing.assert_allclose(rate_moved, rate, rtol=1e-5)


def test_communication_beats_every_scheme_on_sum_rate(batch):
    """On the paper scenario no scheme's allocation has a larger sum rate, and the optimum
    usually switches weak sensors off (model §3.3)."""
    s, states = batch
    B_comm = _run("communication", states, s)
    best = np.asarray(_sum_rate(B_comm, states.h2, s))
    for name in ("equal", "sensing", "greedy"):
        other = np.asarray(_sum_rate(_run(name, states, s), states.h2, s))
        assert np.all(best >= other * (1 - 1e-5)), name
    assert np.mean(np.sum(np.asarray(B_comm) == 0, axis=1) >= 1) > 0.5


@pytest.mark.slow  # float64 compilations of communication and greedy for K = 2
def test_weak_channels_leave_budget_unspent(x64):
    """Sensors that all peak below B_max: both communication and greedy stop at the peaks
    rather than push the rates down past them."""
    s = _small_scenario(2, 100e3)
    # batch sizes as in the tests below and above, so the compiled schemes are reused
    states = _states_with_channels(np.tile([3.0e4, 3.5e4], (GRID_STATES, 1)))
    B = _run("communication", jax.tree.map(lambda v: v[:N_DRAWS], states), s)[0]
    assert float(B.sum()) < 0.9 * 100e3
    rate, slope = rates.rate_fns(jax.tree.map(lambda v: v[0], states), s)
    R, dR = slope(B)
    np.testing.assert_allclose(np.asarray(dR * B / R), 0.0, atol=1e-5)  # R' = 0: the peaks
    B_g = _run("greedy", states, s)
    assert np.all(np.asarray(B_g.sum(axis=1)) < 0.9 * 100e3)
    equal = _run("equal", states, s)
    assert np.all(np.asarray(_trace_cost(B_g, states, s) < _trace_cost(equal, states, s)))


# ------------------------------------------------------------------------ greedy


@pytest.mark.parametrize(
    "system, num_sensors",
    [
        # float64 compilation of the unrolled K×K form, its gradient and the reference
        pytest.param("paper", None, marks=pytest.mark.slow),
        # above MAX_UNROLLED_SENSORS: the n×n square-root form
        pytest.param("k10", None, marks=pytest.mark.slow),
        pytest.param("paper", 16, marks=pytest.mark.slow),
    ],
    ids=["K4n4", "K10n10", "K16n4"],
)
def test_expected_cost_fn_matches_posterior_cov_and_its_gradient(system, num_sensors, x64):
    """The fast objective's value and closed-form gradient against the filter and autodiff
    of it; silent sensors (π_k = 0) get a finite gradient."""
    s = paper_scenario(system=system, num_sensors=num_sensors, B_max=100e3)
    K = s.num_sensors
    states = _states(jax.random.PRNGKey(5), s, 16)
    B = jax.random.dirichlet(jax.random.PRNGKey(6), jnp.ones(K), (16, 6)) * s.B_max
    B = B.at[:, :3, 0].set(0.0).at[:, 3, :2].set(0.0)

    @jax.jit
    def compare(B, states):
        def one(b, x):
            value, value_and_grad = greedy.expected_cost_fn(x, s)
            ref = lambda bb: jnp.trace(s.M @ env.posterior_cov(bb, x, s))  # noqa: E731
            return value(b), *value_and_grad(b), jax.vmap(jax.value_and_grad(ref))(b)

        return jax.vmap(one)(B, states)

    f_value, f, g, (f_ref, g_ref) = compare(B, states)
    np.testing.assert_allclose(f, f_ref, rtol=1e-10)
    np.testing.assert_allclose(f_value, f_ref, rtol=1e-10)
    assert np.all(np.isfinite(g))
    ok = np.all(np.isfinite(np.asarray(g_ref)), axis=-1)  # autodiff through √π is NaN at π = 0
    assert ok.mean() > 0.3
    np.testing.assert_allclose(np.asarray(g)[ok], np.asarray(g_ref)[ok], rtol=1e-7, atol=1e-14)


@pytest.mark.slow  # 8 greedy episodes at K = 8
@pytest.mark.xfail(
    strict=True,
    reason="package limitation: greedy's n×n form solves S = I + FᵀΠF by elimination, which "
    "meets zero pivots in float32 at precisions ~1e9 (σ_w² = 1e-9, K > 6): 75% of 8 episodes "
    "diverge. Building S's QR factor instead (control.information_factor) fixes it but made "
    "greedy 2.2x slower at K = n = 10, so it was not taken",
)
def test_greedy_state_form_stays_finite_at_huge_precisions():
    """σ_w² = 1e-9 (precisions up to 1e9) at K = 8 > MAX_UNROLLED_SENSORS, float32: every
    greedy episode stays finite and greedy beats equal. Solving greedy's S = I + FᵀΠF by
    elimination met zero pivots on the states greedy visits: half the episodes went
    non-finite, all diverged."""
    from sc3jax.evaluation import evaluate

    K = 8
    s = paper_scenario(num_sensors=K, B_max=400e3, sigma_w2=np.full(K, 1e-9))
    assert K > greedy.MAX_UNROLLED_SENSORS
    key = jax.random.PRNGKey(0)
    result, equal = (evaluate(s, name, key, 8) for name in ("greedy", "equal"))
    assert result.nonfinite == 0 and result.diverged == 0
    assert float(result.cost_mean) < float(equal.cost_mean)


def test_greedy_never_worse_than_equal(batch):
    s, states = batch
    f_greedy = np.asarray(_trace_cost(_run("greedy", states, s), states, s))
    f_equal = np.asarray(_trace_cost(_run("equal", states, s), states, s))
    assert np.all(f_greedy <= f_equal * (1 + 1e-5))
    assert np.mean(f_greedy < f_equal * (1 - 1e-3)) > 0.5


@pytest.mark.slow  # compiles greedy's pair-drop search above its unrolled size
def test_greedy_above_the_pair_drop_size_is_feasible_and_beats_its_fixed_points():
    """K = 24 sensors on the 4-state plant: ranked-prefix starts (linear in K), the budget
    met, never worse than equal or any single sensor with the whole budget."""
    s = paper_scenario(num_sensors=24, B_max=100e3)
    K = s.num_sensors
    assert K > greedy.MAX_PAIR_DROP_SENSORS
    states = _states(jax.random.PRNGKey(13), s, 16)
    B = np.asarray(_run("greedy", states, s), np.float64)
    assert np.all(np.isfinite(B)) and np.all(B >= 0)
    assert np.all(B.sum(axis=1) <= float(s.B_max) * (1 + 1e-5))
    f = np.asarray(_trace_cost(jnp.asarray(B, jnp.float32), states, s))
    fixed = np.concatenate([np.full((1, K), 1.0 / K), np.eye(K)]) * float(s.B_max)
    f_fixed = jax.vmap(lambda x: jax.vmap(lambda b: jnp.trace(s.M @ env.posterior_cov(b, x, s)))(
        jnp.asarray(fixed, jnp.float32)))(states)  # fmt: skip
    assert np.all(f <= np.asarray(f_fixed).min(axis=1) * (1 + 1e-5))
    # the prefixes: nested equal splits over the best sensors alone, on the simplex
    cost = jnp.asarray(np.random.default_rng(0).permutation(K), jnp.float32)
    W = np.asarray(greedy.ranked_prefix_starts(cost))
    assert W.shape == (K - 1, K)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, rtol=1e-6)
    order = np.argsort(np.asarray(cost))
    for m, row in enumerate(W, start=2):
        assert set(np.flatnonzero(row)) == set(order[:m])


@pytest.mark.slow  # its own float64 compilations of greedy and of a 4001-point grid
def test_greedy_matches_grid_search_k2(x64):
    line = jnp.linspace(0.0, 1.0, 4001)[:, None] * jnp.asarray([1.0, -1.0]) + jnp.asarray([0, 1])

    @jax.jit
    def grid_min(states, s):  # the full-budget line B = (B_1, B_max − B_1)
        cost = lambda x: jax.vmap(lambda b: jnp.trace(s.M @ env.posterior_cov(b, x, s)))  # noqa: E731
        return jax.vmap(lambda x: jnp.min(cost(x)(s.B_max * line)))(states)

    for B_max in (20e3, 50e3):
        s = _small_scenario(2, B_max, g=np.array([3e-13, 1e-12]))
        states = _states(jax.random.PRNGKey(int(B_max)), s, GRID_STATES)
        B = _run("greedy", states, s)
        f = np.asarray(_trace_cost(B, states, s))
        grid = np.asarray(grid_min(states, s))
        assert np.all(f <= grid * (1 + 1e-6))
        np.testing.assert_allclose(f, grid, rtol=1e-4)
        assert np.all(np.asarray(B.sum(axis=1)) <= B_max * (1 + 1e-12))
