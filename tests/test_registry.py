"""The registries: schemes (sc3jax.schemes, model §3) and agents (sc3jax.agents, model §4,
§6) — registration, lookup errors that list the names, configs and presets, bound schemes,
seed batches."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import agents, schemes
from sc3jax.agents import ppo, sac, td3
from sc3jax.loop import wrappers
from sc3jax.loop.scenario import paper_scenario


@pytest.fixture
def scheme_registry():
    """Restore the scheme registry after a test that registers schemes."""
    saved = dict(schemes.SCHEMES)
    yield schemes.SCHEMES
    schemes.SCHEMES.clear()
    schemes.SCHEMES.update(saved)


# --------------------------------------------------------------------------- schemes


def test_builtin_schemes_in_table_order():
    assert schemes.scheme_names() == (
        "equal",
        "sensing",
        "communication",
        "greedy",
        "mpc",
        "prescient",
        "full",
    )
    assert tuple(schemes.SCHEMES) == schemes.scheme_names()
    assert schemes.get_scheme("greedy") is schemes.greedy.greedy
    assert schemes.get_scheme("equal") is schemes.baselines.equal
    assert schemes.get_scheme("full") is schemes.reference.full


def test_causal_schemes_are_the_registered_ones_without_the_bound(scheme_registry):
    from sc3jax.schemes.registry import causal_scheme_names, is_causal_scheme

    assert causal_scheme_names() == tuple(n for n in schemes.scheme_names() if n != "prescient")
    assert not is_causal_scheme("prescient") and not is_causal_scheme("nope")
    schemes.register("half")(lambda key, state, scenario: scenario.B_max / 2)
    assert is_causal_scheme("half") and causal_scheme_names()[-1] == "half"


def test_register_a_scheme(scheme_registry):
    @schemes.register("half")
    def half(key, state, scenario):
        return jnp.full((scenario.num_sensors,), 0.5 / scenario.num_sensors) * scenario.B_max

    assert schemes.scheme_names()[-1] == "half" and "half" in schemes.scheme_names()
    assert schemes.get_scheme("half") is half
    with pytest.raises(ValueError, match="'half' is registered already"):
        schemes.register("half")(lambda key, state, scenario: None)
    with pytest.raises(ValueError, match="registered already"):
        schemes.register("equal")(half)
    assert schemes.get_scheme("equal") is schemes.baselines.equal  # not replaced


def test_unknown_scheme_lists_the_names():
    with pytest.raises(ValueError) as err:
        schemes.get_scheme("nope")
    assert "nope" in str(err.value)
    for name in schemes.scheme_names():
        assert name in str(err.value)


def test_bind():
    b = schemes.bind("sensing")
    assert isinstance(b, schemes.BoundScheme) and b.name == "sensing" and b.params is None
    assert b.scheme is schemes.get_scheme("sensing")
    assert schemes.bind("sensing", "s2").name == "s2"

    def mine(key, state, scenario):
        return state.h2

    assert schemes.bind(mine).name == "mine" and schemes.bind(mine).scheme is mine
    assert schemes.bind(b) is b and schemes.bind(b, "x").name == "x"
    # factories are hashable by identity: equal bound schemes share one compiled program
    assert hash(schemes.FixedScheme(mine)) == hash(schemes.FixedScheme(mine))
    assert schemes.FixedScheme(mine) == schemes.FixedScheme(mine)
    leaves, tree = jax.tree.flatten(schemes.BoundScheme(schemes.FixedScheme(mine), {"w": 1.0}))
    assert leaves == [1.0] and jax.tree.unflatten(tree, [2.0]).params == {"w": 2.0}
    with pytest.raises(ValueError, match="known schemes"):
        schemes.bind("nope")


# --------------------------------------------------------------------------- agents


def test_registered_agents():
    assert tuple(agents.AGENTS) == ("apg", "ppo", "sac", "td3")
    for name, config_type in (("ppo", agents.PPOConfig), ("sac", agents.SACConfig),
                              ("td3", agents.TD3Config), ("apg", agents.APGConfig)):  # fmt: skip
        spec = agents.get_agent(name)
        assert spec.name == name and spec.config_type is config_type
        assert agents.spec_of(config_type()) is spec


def test_default_agent_and_presets():
    """`sc3jax train` with nothing named trains the default agent with its own preset; a
    preset only another agent has picks that agent (paper → the paper's PPO)."""
    assert agents.default_agent_for(None) == agents.DEFAULT_AGENT == "apg"
    assert agents.default_agent_for("paper") == "ppo"
    assert agents.default_agent_for("sb3") == "sac"
    few, many = paper_scenario(), paper_scenario(num_sensors=agents.apg.MANY_SENSORS)
    for spec in agents.AGENTS.values():
        assert spec.default_preset in spec.presets
        assert spec.default_preset_for(None) == spec.default_preset
        assert {spec.default_preset_for(few), spec.default_preset_for(many)} <= set(spec.presets)
    apg = agents.get_agent("apg")
    assert apg.default_preset_for(few) == apg.default_preset == "best"
    assert apg.default_preset_for(many) == "mpc_residual_floor"
    assert apg.default_candidates_for(many) == ("mpc_residual_floor", "best")
    just_below = paper_scenario(num_sensors=agents.apg.MANY_SENSORS - 1)  # a sharp line
    assert apg.default_candidates_for(just_below) == ("best",)
    with pytest.raises(ValueError, match="no agent has preset 'fast'"):
        agents.default_agent_for("fast")


def test_unknown_agent_lists_the_names():
    with pytest.raises(ValueError) as err:
        agents.get_agent("dqn")
    assert "dqn" in str(err.value) and all(n in str(err.value) for n in agents.AGENTS)
    with pytest.raises(TypeError, match="dict"):
        agents.spec_of({"total_steps": 10})
    with pytest.raises(ValueError, match="registered already"):
        agents.register_agent(agents.get_agent("ppo"))


def test_make_config_defaults_presets_and_fields():
    tuned = agents.make_config("ppo", "tuned")
    assert tuned.reward == "expected"
    assert (tuned.reward_scale, tuned.normalize_obs) == (0.1, True)
    assert agents.make_config("ppo") == agents.PPOConfig()
    assert agents.make_config("ppo", "paper") == agents.PPOConfig()
    assert ppo.DEFAULT_PRESET == "tuned"
    # fields win over the preset
    mixed = agents.make_config("ppo", "tuned", reward="sampled", epochs=3)
    assert (mixed.reward, mixed.reward_scale, mixed.epochs) == ("sampled", 0.1, 3)
    assert agents.make_config("td3", "tuned", policy_delay=4).policy_delay == 4
    assert agents.make_config("sac", "tuned").reward == "expected"
    with pytest.raises(ValueError, match="preset.*paper"):
        agents.make_config("sac", "paper")
    with pytest.raises(ValueError, match="PPOConfig.epochs"):
        agents.make_config("ppo", epochs=0)


def test_action_maps_of_configs():
    assert agents.action_map_of(agents.PPOConfig()) is wrappers.action_to_bandwidth
    sched = agents.PPOConfig(action="scheduling")
    assert agents.action_map_of(sched) is wrappers.schedule_to_bandwidth
    assert agents.action_map_of(agents.SACConfig()) is wrappers.action_to_bandwidth
    assert agents.action_map_of(agents.TD3Config()) is wrappers.action_to_bandwidth


def test_seed_batches_and_bound_agents():
    """num_agents / select_agent on a vmapped batch; as_scheme binds the policy parameters
    (the train state's actor, PPO's observation statistics too) under one hashable factory."""
    s = paper_scenario(horizon=5)
    config = agents.PPOConfig(normalize_obs=True)
    keys = jax.random.split(jax.random.key(0), 3)
    batch = jax.jit(jax.vmap(lambda k: ppo.init_state(k, s, config)))(keys)
    one = agents.select_agent(batch, 1)
    assert agents.num_agents(batch) == 3 and agents.num_agents(one) == 0
    for a, b in zip(jax.tree.leaves(one.params), jax.tree.leaves(batch.params), strict=True):
        np.testing.assert_array_equal(a, b[1])
    bound = agents.as_scheme(one, config)
    assert bound.name == "drl" and agents.as_scheme(one, config, "x").name == "x"
    params, stats = bound.params
    assert params is one.params and stats is one.obs_stats
    other = agents.as_scheme(agents.select_agent(batch, 2), config)
    assert bound.factory == other.factory and hash(bound.factory) == hash(other.factory)
    assert agents.as_scheme(one, agents.PPOConfig()).factory != bound.factory
    for algo in (sac, td3):
        cfg = agents.make_config(algo.AGENT.name, total_steps=50, log_every=50)
        assert agents.spec_of(cfg) is algo.AGENT
