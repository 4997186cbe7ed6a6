"""The evaluator (sc3jax.evaluation, model §7): common random numbers, divergence reporting,
pooling, and trained agents as bound schemes (one compiled evaluation per agent config).
The command line is tested in tests/test_cli.py."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import agents, schemes
from sc3jax.agents import ppo
from sc3jax.evaluation import RESULT_KEYS, evaluate, pooled
from sc3jax.evaluation.evaluate import _evaluate_jit, evaluate_many, evaluate_timed
from sc3jax.loop.scenario import paper_scenario
from sc3jax.schemes import bind

EPISODES = 64  # as tests/test_sweep.py and tests/test_cli.py: shared compilations


@pytest.fixture(scope="module")
def scenario():
    return paper_scenario(B_max=50e3)


#: Most tests evaluate "equal" on `EPISODES` episodes of the 40-cycle paper horizon: one
#: compiled evaluation (per test process) serves them all.


def test_same_key_is_bit_identical(scenario):
    key = jax.random.PRNGKey(7)
    a = evaluate(scenario, "equal", key, episodes=EPISODES)
    b = evaluate(scenario, "equal", key, episodes=EPISODES)
    np.testing.assert_array_equal(a.episode_cost, b.episode_cost)
    assert a.to_dict() == b.to_dict()
    c = evaluate(scenario, "equal", jax.random.PRNGKey(8), episodes=EPISODES)
    assert not np.array_equal(a.episode_cost, c.episode_cost)


def test_common_random_numbers_across_schemes(scenario):
    """Two schemes that allocate identically must give identical episodes: the draws
    depend on the key only, not on the scheme."""

    def equal_copy(key, state, scn):
        return jnp.full((scn.num_sensors,), scn.B_max / scn.num_sensors)

    key = jax.random.PRNGKey(3)
    a = evaluate(scenario, "equal", key, episodes=EPISODES)
    b = evaluate(scenario, equal_copy, key, episodes=EPISODES)
    np.testing.assert_allclose(a.episode_cost, b.episode_cost, rtol=1e-6)


@pytest.mark.slow  # compiles the evaluation of every scheme (greedy, communication: ~30 s each)
def test_full_is_a_lower_reference(scenario):
    key = jax.random.PRNGKey(0)
    ref = evaluate(scenario, "full", key, episodes=EPISODES)
    for name in schemes.SCHEMES:
        r = evaluate(scenario, name, key, episodes=EPISODES)
        assert ref.cost_mean <= r.cost_mean + r.cost_ci95 + ref.cost_ci95, name
        assert np.isclose(r.state_cost + r.input_cost, r.cost_mean, rtol=1e-4)


def test_divergence_is_reported_not_nan():
    scn = paper_scenario(B_max=10e3)
    r = evaluate(scn, "equal", jax.random.PRNGKey(0), episodes=EPISODES)
    assert r.diverged > 0.9
    assert np.isfinite(r.cost_mean) and np.isfinite(r.cost_ci95)


@pytest.mark.slow  # its own compilation (horizon 400)
def test_float32_overflow_is_counted_not_averaged():
    # A long horizon overflows float32: the overflowed episodes are counted, not averaged.
    long = paper_scenario(B_max=10e3, horizon=400)
    r = evaluate(long, "equal", jax.random.PRNGKey(0), episodes=50)
    assert r.nonfinite > 0 and r.diverged == 1.0
    assert np.isnan(r.cost_mean) or np.isfinite(r.cost_mean)


def test_pooled_equals_one_big_evaluation(scenario):
    a = evaluate(scenario, "equal", jax.random.PRNGKey(1), episodes=EPISODES)
    b = evaluate(scenario, "equal", jax.random.PRNGKey(2), episodes=EPISODES)
    p = pooled("both", [a, b])
    assert p.episodes == 2 * EPISODES
    np.testing.assert_allclose(p.cost_mean, np.mean(np.r_[a.episode_cost, b.episode_cost]))
    np.testing.assert_allclose(p.state_cost, (a.state_cost + b.state_cost) / 2, rtol=1e-6)


def test_bad_input_is_rejected(scenario):
    with pytest.raises(ValueError, match="episodes"):
        evaluate(scenario, "equal", jax.random.PRNGKey(0), episodes=0)
    with pytest.raises(ValueError, match="known schemes"):
        evaluate(scenario, "nonexistent", jax.random.PRNGKey(0))


def test_result_dict_has_the_result_keys(scenario):
    r = evaluate(scenario, "equal", jax.random.PRNGKey(0), episodes=EPISODES)
    d = r.to_dict()
    assert set(RESULT_KEYS) <= set(d) and d["episodes"] == EPISODES
    assert r.scheme == "equal" and len(r.bandwidth_share) == scenario.num_sensors
    np.testing.assert_allclose(r.bandwidth_share, 0.25, rtol=1e-6)


# --------------------------------------------------------------------------- agents


def _spread(params, head):
    """Params with the actor's output layer scaled by 100: deterministic actions spread."""
    out = params["params"][head]["out"]
    out = {**out, "kernel": 100.0 * out["kernel"]}
    return {"params": {**params["params"], head: {**params["params"][head], "out": out}}}


def _agent(algo, scenario, seed=0, **fields):
    """A fresh agent (train state with a spread actor) of `algo`, and its config."""
    if algo != "ppo":
        fields = {"total_steps": 100, "log_every": 100, **fields}
    config = agents.make_config(algo, **fields)
    state = agents.get_agent(algo).init_state(jax.random.key(seed), scenario, config)
    if algo == "ppo":
        return state.replace(params=_spread(state.params, "actor")), config
    learner = state.learner.replace(actor_params=_spread(state.learner.actor_params, "head"))
    return state.replace(learner=learner), config


def _assert_same_results(a, b):
    np.testing.assert_allclose(a.episode_cost, b.episode_cost, rtol=1e-5)
    for k, v in a.to_dict().items():
        np.testing.assert_allclose(v, b.to_dict()[k], rtol=1e-5, err_msg=k)


@pytest.mark.slow  # compiles PPO's evaluation twice
def test_ppo_agents_share_one_compiled_evaluation_equal_to_the_plain_scheme(scenario):
    """Two PPO agents of one config evaluated one after the other as bound schemes
    (parameters traced): one compilation. Each result equals evaluating the agent's plain
    Scheme function (parameters closed over) on the same draws."""
    config = ppo.PPOConfig(hidden=16)  # no other test evaluates this config
    first, second = (_agent("ppo", scenario, seed=i, hidden=16)[0] for i in (1, 2))
    key = jax.random.PRNGKey(0)
    before = _evaluate_jit._cache_size()
    a = evaluate(scenario, agents.as_scheme(first, config), key, episodes=32)
    assert _evaluate_jit._cache_size() == before + 1
    b = evaluate(scenario, agents.as_scheme(second, config), key, episodes=32)
    assert _evaluate_jit._cache_size() == before + 1
    assert a.scheme == b.scheme == "drl"
    assert not np.allclose(a.episode_cost, b.episode_cost)  # two different agents
    assert np.ptp(b.bandwidth_share) > 0.05  # the spread actor does not split equally
    plain = evaluate(scenario, agents.agent_scheme(second, config), key, episodes=32,
                     name="drl")  # fmt: skip
    _assert_same_results(b, plain)


@pytest.mark.slow  # compiles SAC's evaluation twice
def test_sac_agent_as_bound_scheme_equals_its_plain_scheme(scenario):
    state, config = _agent("sac", scenario)
    key = jax.random.PRNGKey(11)
    bound = evaluate(scenario, agents.as_scheme(state, config, "sac"), key, episodes=32)
    plain = evaluate(scenario, agents.agent_scheme(state, config), key, episodes=32, name="sac")
    assert bound.scheme == plain.scheme == "sac"
    _assert_same_results(bound, plain)
    assert np.ptp(bound.bandwidth_share) > 0.05


def test_labels_do_not_recompile(scenario):
    """`sc3jax train` labels each seed's evaluation (name=f"drl_seed{i}"): a label must not
    make a new compiled evaluation (the name is a static field of the bound scheme), in
    `evaluate`, `evaluate_many` or `evaluate_timed`; the results carry the labels."""
    key = jax.random.PRNGKey(0)
    first = evaluate(scenario, "equal", key, episodes=EPISODES)
    before = _evaluate_jit._cache_size()
    r = evaluate(scenario, "equal", key, episodes=EPISODES, name="equal_seed0")
    assert r.scheme == "equal_seed0" and r.cost_mean == first.cost_mean
    timed, _, _ = evaluate_timed(scenario, "equal", key, EPISODES, name="equal_seed1")
    assert timed.scheme == "equal_seed1" and timed.cost_mean == first.cost_mean
    assert _evaluate_jit._cache_size() == before
    many = evaluate_many(scenario, [bind("equal", "a")], key, EPISODES)
    size = _evaluate_jit._cache_size()
    assert list(evaluate_many(scenario, [bind("equal", "b")], key, EPISODES)) == ["b"]
    assert list(many) == ["a"] and _evaluate_jit._cache_size() == size


@pytest.mark.slow  # compiles mpc's stacked evaluation
def test_a_stack_of_one_scenario_evaluates_like_the_scenario():
    """`evaluate_stacked` of a one-scenario stack (vmapped, it crashed jax 0.10.2's XLA:CPU
    with mpc) runs unbatched, so its episodes are `evaluate`'s to float rounding."""
    from sc3jax.evaluation import evaluate_stacked
    from sc3jax.loop.scenario import stack

    s = paper_scenario(B_max=40e3)
    key = jax.random.PRNGKey(0)
    summary = jax.device_get(evaluate_stacked(stack([s]), "mpc", key, 16))
    single = evaluate(s, "mpc", key, 16)
    assert summary["cost"].shape == (1,) and summary["episode_cost"].shape == (1, 16)
    np.testing.assert_allclose(summary["episode_cost"][0], single.episode_cost, rtol=1e-6)


def test_a_stack_that_does_not_divide_over_the_mesh_is_refused():
    """Refused before anything compiles (only the mesh's size is read: a stand-in)."""
    from types import SimpleNamespace

    from sc3jax.evaluation import evaluate_stacked
    from sc3jax.loop.scenario import stack

    stacked = stack([paper_scenario(B_max=b) for b in (40e3, 50e3, 60e3)])
    with pytest.raises(ValueError, match="scenarios: a stack of 3 does not divide over .* 2 "):
        evaluate_stacked(stacked, "equal", jax.random.key(0), 4, mesh=SimpleNamespace(size=2))
