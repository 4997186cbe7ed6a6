"""The residual token policy (APG's `prior`, model §6.4): the inverse of the paper's
bandwidth split, an untrained residual actor allocates what its prior does, its gradient
against finite differences in float64, and its settings are checked."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import agents, env, paper_scenario
from sc3jax.agents import apg, tokens
from sc3jax.evaluation import evaluate
from sc3jax.loop.wrappers import action_to_bandwidth, shares_to_action
from sc3jax.schemes import planning
from sc3jax.schemes.registry import get_scheme

SMALL = {"num_envs": 3, "window": 1, "hidden": 8}


def test_shares_to_action_inverts_the_bandwidth_split():
    """eq. B_k of `shares_to_action(w)` is w · B_max for shares with zeros and ties, and
    the action lies in [−1, 1]."""
    rng = np.random.default_rng(0)
    shares = rng.dirichlet(np.ones(6), 50)
    shares[:10, :3] = 0.0  # sensors switched off
    shares[10:20] = 1.0  # the equal split
    shares = jnp.asarray(shares / shares.sum(axis=1, keepdims=True), jnp.float32)
    action = shares_to_action(shares)
    assert float(jnp.min(action)) >= -1.0 and float(jnp.max(action)) <= 1.0
    np.testing.assert_allclose(action_to_bandwidth(action, 40e3), shares * 40e3, atol=1e-2)


@pytest.mark.parametrize("floor", [1e-4, 1e-7])
def test_prior_floor_is_what_a_switched_off_sensor_gets(floor):
    """With a zero correction, eq. B_k of the residual shares in float32 gives a sensor the
    prior switches off floor·B_max to 15 % (the action's float32 spacing near −1, ~6e-8,
    is a tenth of a 1e-7 floor), and every other sensor its prior's bandwidth to K·floor
    relative."""
    rng = np.random.default_rng(1)
    prior = rng.dirichlet(np.ones(10), 20)
    prior[:, :3] = 0.0
    prior = jnp.asarray(prior / prior.sum(axis=1, keepdims=True), jnp.float32)
    shares = apg.residual_shares(prior, jnp.zeros_like(prior), floor)
    B = np.asarray(action_to_bandwidth(shares_to_action(shares), 200e3))
    np.testing.assert_allclose(B[:, :3], floor * 200e3 / (1 + 3 * floor), rtol=0.15)
    np.testing.assert_allclose(B[:, 3:], np.asarray(prior[:, 3:]) * 200e3,
                               rtol=10 * floor + 1e-5)  # fmt: skip


@jax.jit
def _visited_states(scenario):
    """Four states, each after a reset and three unequal-split cycles."""

    def one(key):
        state, _ = env.reset(key, scenario)
        w = jnp.linspace(1.0, 2.0, scenario.num_sensors)
        for k in jax.random.split(key, 3):
            state = env.step_bandwidth(k, state, scenario.B_max * w / jnp.sum(w), scenario)[0]
        return state

    return jax.vmap(one)(jax.random.split(jax.random.key(3), 4))


def _residual_config(prior: str) -> apg.APGConfig:
    return agents.make_config("apg", "tokens", prior=prior, total_steps=16, **SMALL)


@pytest.mark.parametrize(
    "prior, num_sensors",
    [("sensing", 5), pytest.param("greedy", 3, marks=pytest.mark.slow),
     pytest.param("greedy", 8, marks=pytest.mark.slow),  # greedy's K×K and n×n forms
     pytest.param("mpc", 3, marks=pytest.mark.slow)],  # preset mpc_residual's prior
)  # fmt: skip
def test_untrained_residual_allocates_its_prior(prior, num_sensors):
    """A fresh residual actor (zero output layer) allocates its prior's bandwidths, computed
    from the hub's observation, to 1e-3 of the budget (the floor of the switched-off
    shares, and greedy's flat optimum under the observation's rounding of P), at the
    expected cost tr(M P_t) of the prior to K·PRIOR_FLOOR relative (the floor's share of
    each switched-off sensor is spent below its rate onset)."""
    s = paper_scenario(num_sensors=num_sensors, B_max=5e3 * num_sensors)
    config = _residual_config(prior)
    state = apg.init_state(jax.random.key(0), s, config)
    visited = _visited_states(s)
    allocate = get_scheme(prior)

    @jax.jit
    def both(visited):
        obs = jax.vmap(env.observe, in_axes=(0, None))(visited, s)
        action = apg.policy_action(apg.policy_params(state), obs, config, s)
        B = action_to_bandwidth(action, s.B_max)
        B_prior = jax.vmap(lambda st: allocate(jax.random.key(0), st, s))(visited)
        cost = jax.vmap(lambda b, st: jnp.sum(s.M * env.posterior_cov(b, st, s)))
        return B, B_prior, cost(B, visited), cost(B_prior, visited)

    B, B_prior, cost, cost_prior = both(visited)
    assert float(jnp.max(jnp.abs(B_prior - B_prior[:, :1]))) > 0.05 * float(s.B_max)  # unequal
    np.testing.assert_allclose(B, B_prior, atol=1e-3 * float(s.B_max))
    np.testing.assert_allclose(cost, cost_prior, rtol=num_sensors * tokens.PRIOR_FLOOR)


@pytest.mark.slow  # ~10 s: float64 compilations (APG's window gradient: test_apg's fast FD test)
def test_residual_gradient_matches_finite_differences(x64):
    """d(one-cycle loss)/dθ along a random direction equals the central difference in
    float64, from an actor whose correction is not zero, on the sensing prior (a constant
    of the cycle: it is computed from the window's first state)."""
    s = paper_scenario(num_sensors=3, B_max=20e3, dtype=jnp.float64)
    config = _residual_config("sensing")
    state = apg.init_state(jax.random.key(0), s, config)
    draws = iter(jax.random.split(jax.random.key(5), 64))
    params = jax.tree.map(
        lambda p: 0.3 * jax.random.normal(next(draws), p.shape, jnp.float64), state.actor_params
    )
    direction = jax.tree.map(lambda p: jax.random.normal(next(draws), p.shape, p.dtype), params)
    keys = jax.random.split(jax.random.key(1), config.num_envs)[None]
    resets = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
    env_state = resets(jax.random.split(jax.random.key(2), config.num_envs), s)[0]

    def loss(params):
        return apg.window_loss(params, state.obs_stats, env_state, keys, s, config)[0]

    # one compiled program gives the gradient and the losses of the central difference
    loss_and_grad = jax.jit(jax.value_and_grad(loss))

    def loss_along(step: float) -> jax.Array:
        return loss_and_grad(jax.tree.map(lambda p, d: p + step * d, params, direction))[0]

    grad = loss_and_grad(params)[1]
    analytic = sum(jnp.vdot(g, d) for g, d in
                   zip(jax.tree.leaves(grad), jax.tree.leaves(direction), strict=True))  # fmt: skip
    eps = 1e-6
    numeric = (loss_along(eps) - loss_along(-eps)) / (2 * eps)
    assert abs(float(analytic)) > 1e-6  # the correction matters
    np.testing.assert_allclose(float(analytic), float(numeric), rtol=1e-6)


def test_observation_key_is_a_hash_of_the_channel(x64):
    """`observation_key` is a function of the observed channel alone (x̂ and P do not move
    it), in float32 and float64, and distinct channels give distinct keys whose first
    uniform draws are uniform (Kolmogorov–Smirnov): the "observation" prior's paths are
    fresh each cycle."""
    from scipy import stats

    for dtype in (jnp.float32, jnp.float64):
        s = paper_scenario(num_sensors=4, B_max=20e3, dtype=dtype)
        keys = jax.random.split(jax.random.key(0), 512)
        states = jax.vmap(env.reset, in_axes=(0, None))(keys, s)[0]
        obs = jax.vmap(env.observe, in_axes=(0, None))(states, s)
        draws = jax.vmap(lambda o: jax.random.uniform(tokens.observation_key(o)))(obs)
        moved = obs._replace(xhat=obs.xhat + 1.0, cov=2.0 * obs.cov)
        again = jax.vmap(lambda o: jax.random.uniform(tokens.observation_key(o)))(moved)
        np.testing.assert_array_equal(draws, again)
        assert len(np.unique(np.asarray(draws))) == len(draws)
        assert stats.kstest(np.asarray(draws, np.float64), "uniform").pvalue > 1e-3


@pytest.mark.slow  # ~20 s: mpc's compilations
def test_keyed_priors_plan_on_fresh_paths():
    """The mpc prior plans with `observation_key` ("observation"), with the given cycle
    keys ("scheme"; the observation's where none is given), not with key 0 (the shares
    differ); a deterministic greedy prior is the same in every mode."""
    s = paper_scenario(num_sensors=3, B_max=15e3)
    obs = jax.vmap(env.observe, in_axes=(0, None))(_visited_states(s), s)
    cycle_keys = jax.random.split(jax.random.key(7), 4)
    mpc = get_scheme("mpc")

    @jax.jit
    def all_shares(obs, cycle_keys):
        got = {(scheme, key_from): tokens.prior_shares(obs, s, scheme, key_from, cycle_keys)
               for scheme in ("greedy", "mpc") for key_from in tokens.PRIOR_KEYS}  # fmt: skip
        got["mpc", "scheme without key"] = tokens.prior_shares(obs, s, "mpc", "scheme")

        def by_hand(o, key):
            return planning.bandwidth_shares(mpc(key, tokens.hub_state(o, s), s))

        by_observation = jax.vmap(lambda o: by_hand(o, tokens.observation_key(o)))(obs)
        return got, by_observation, jax.vmap(by_hand)(obs, cycle_keys)

    got, by_observation, by_cycle_key = all_shares(obs, cycle_keys)
    np.testing.assert_allclose(got["mpc", "observation"], by_observation, atol=1e-6)
    np.testing.assert_allclose(got["mpc", "scheme without key"], by_observation, atol=1e-6)
    np.testing.assert_allclose(got["mpc", "scheme"], by_cycle_key, atol=1e-6)
    for key_from in ("observation", "scheme"):
        assert float(jnp.max(jnp.abs(got["mpc", key_from] - got["mpc", "fixed"]))) > 1e-3
        np.testing.assert_array_equal(got["greedy", key_from], got["greedy", "fixed"])


@pytest.mark.slow  # ~40 s: two mpc evaluations
def test_scheme_keyed_residual_shares_mpcs_random_numbers():
    """An untrained residual of mpc with prior_key "scheme", evaluated on mpc's key, plans
    on mpc's own paths every cycle: its per-episode costs follow mpc's (to ~0.05 %, the
    prior floor's and the observation's rounding of P, where a flat plan may turn), while
    with the fixed key 0 they differ by the planning noise (~5 % at this short horizon)."""
    s = paper_scenario(num_sensors=3, B_max=15e3, horizon=12)
    costs = {}
    for key_from in ("scheme", "fixed"):
        config = dataclasses.replace(_residual_config("mpc"), prior_key=key_from)
        state = apg.init_state(jax.random.key(0), s, config)
        drl = agents.as_scheme(state, config)
        costs[key_from] = evaluate(s, drl, jax.random.key(4), episodes=16).episode_cost
    mpc_cost = evaluate(s, "mpc", jax.random.key(4), episodes=16).episode_cost
    same_paths = np.abs(costs["scheme"] - mpc_cost) / mpc_cost
    fixed_paths = np.abs(costs["fixed"] - mpc_cost) / mpc_cost
    assert same_paths.max() < 0.02
    assert np.median(fixed_paths) > 20 * np.median(same_paths)


def test_prior_settings_are_checked():
    """A prior needs the token network and a causal scheme, its key and floor need a
    prior, and the floor lies in (0, MAX_PRIOR_FLOOR]; the error names the field."""
    with pytest.raises(ValueError, match=r"APGConfig.prior: needs network 'tokens'"):
        apg.APGConfig(prior="greedy")
    with pytest.raises(ValueError, match=r"APGConfig.prior: must be '' or a causal"):
        apg.APGConfig(network="tokens", normalize_obs=False, prior="prescient")
    with pytest.raises(ValueError, match=r"APGConfig.prior: must be '' or a causal"):
        apg.APGConfig(network="tokens", normalize_obs=False, prior="no_such_scheme")
    with pytest.raises(ValueError, match=r"APGConfig.prior_key: needs a prior"):
        apg.APGConfig(network="tokens", normalize_obs=False, prior_key="observation")
    with pytest.raises(ValueError, match=r"APGConfig.prior_key: must be one of \('fixed', "):
        apg.APGConfig(network="tokens", normalize_obs=False, prior="greedy", prior_key="fresh")
    with pytest.raises(ValueError, match=r"APGConfig.prior_floor: needs a prior"):
        apg.APGConfig(network="tokens", normalize_obs=False, prior_floor=1e-7)
    for floor in (0.0, -1e-4, float("nan"), 2 * apg.MAX_PRIOR_FLOOR):
        with pytest.raises(ValueError, match=r"APGConfig.prior_floor: must lie in \(0, 0.01\]"):
            apg.APGConfig(network="tokens", normalize_obs=False, prior="greedy", prior_floor=floor)
    with pytest.raises(ValueError, match=r"APGConfig.prior_floor: must be > 0 in float32"):
        apg.APGConfig(network="tokens", normalize_obs=False, prior="greedy", prior_floor=1e-50)


def test_floor_preset_is_the_configuration_measured():
    """Preset mpc_residual_floor is field for field the config of the K = 10 runs the README
    reports for it (their JSON in docs/results; the run's base, its first variant), the
    progress line aside."""
    results = Path(__file__).parents[1] / "docs" / "results"
    measured = sorted(results.glob("apg_ablation_k10_*_mpc_residual_keyed_floor1e-7_*.json"))
    assert len(measured) >= 22
    preset = dataclasses.asdict(agents.make_config("apg", "mpc_residual_floor"))
    for path in measured:
        variant = json.loads(path.read_text())["variants"][0]
        recorded = {**variant["config"], "progress_every": preset["progress_every"]}
        assert {k: preset[k] for k in recorded} == recorded, path.name
