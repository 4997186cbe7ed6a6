"""What SAC and TD3 share (sc3jax.agents.offpolicy, model §6): configs and their checks,
SB3 defaults, presets, and train states without placeholder fields. Each algorithm's
training is tested in tests/test_sac.py and tests/test_td3.py."""

import dataclasses

import jax
import offpolicy_checks
import pytest

from sc3jax import agents
from sc3jax.agents import offpolicy, sac, td3
from sc3jax.loop import scenario as sc


@pytest.fixture(scope="module")
def small_scenario():
    return sc.paper_scenario(B_max=40e3, horizon=20)


@pytest.mark.parametrize(
    ("cls", "field", "value"),
    [
        (agents.SACConfig, "batch_size", 0),
        (agents.SACConfig, "tau", 1.5),
        (agents.SACConfig, "ent_coef", "sometimes"),
        (agents.SACConfig, "reward", "dense"),
        (agents.SACConfig, "learning_rate", float("nan")),
        (agents.TD3Config, "policy_delay", 0),
        (agents.TD3Config, "target_noise_clip", -1.0),
        (agents.TD3Config, "gamma", 0.0),
        (agents.TD3Config, "log_every", 3),  # not a multiple of num_envs = 2
    ],
)
def test_config_validation(cls, field, value):
    kwargs = {field: value}
    if field == "log_every":
        kwargs["num_envs"] = 2
    with pytest.raises(ValueError, match=f"{cls.__name__}.{field}"):
        cls(**kwargs)


def test_defaults_are_sb3():
    s, t = agents.SACConfig(), agents.TD3Config()
    assert (s.learning_rate, s.buffer_size, s.learning_starts, s.batch_size) == (
        3e-4, 1_000_000, 100, 256,
    )  # fmt: skip
    assert (s.tau, s.gamma, s.train_freq, s.gradient_steps, s.ent_coef) == (
        0.005, 0.99, 1, 1, "auto",
    )  # fmt: skip
    assert (t.learning_rate, t.batch_size, t.policy_delay) == (1e-3, 256, 2)
    assert (t.target_policy_noise, t.target_noise_clip, t.exploration_noise) == (0.2, 0.5, 0.1)
    assert agents.SACConfig(total_steps=5000, log_every=500).capacity == 5000


def test_configs_do_not_share_algorithm_fields():
    """Each algorithm's config carries its own settings only (a --policy-delay for SAC is
    an error, not a silently ignored field)."""
    sac_fields = {f.name for f in dataclasses.fields(agents.SACConfig)}
    td3_fields = {f.name for f in dataclasses.fields(agents.TD3Config)}
    shared = {f.name for f in dataclasses.fields(offpolicy.OffPolicyConfig)}
    assert sac_fields - shared == {"ent_coef", "ent_coef_init", "target_entropy"}
    assert td3_fields - shared == {"policy_delay", "target_policy_noise", "target_noise_clip",
                                   "exploration_noise"}  # fmt: skip
    with pytest.raises(TypeError):
        agents.SACConfig(policy_delay=3)
    with pytest.raises(TypeError):
        agents.TD3Config(ent_coef=0.1)


def test_presets():
    for name in ("sac", "td3"):
        tuned = agents.make_config(name, "tuned")
        assert (tuned.reward, tuned.reward_scale) == ("expected", 0.1)
        assert agents.make_config(name, "sb3") == agents.get_agent(name).config_type()
    assert sac.SAC.loss_names == ("critic_loss", "actor_loss", "q_mean", "entropy", "ent_coef")
    assert td3.TD3.loss_names == ("critic_loss", "actor_loss", "q_mean")


def test_train_states_have_no_none_fields(small_scenario):
    """SAC and TD3 each have their own learner type: no leaf of a fresh train state is a
    None placeholder for the other algorithm's fields (as the old shared state had)."""
    configs = {
        "sac": agents.SACConfig(total_steps=200, log_every=100),
        "td3": agents.TD3Config(total_steps=200, log_every=100),
    }
    # the structure is all this needs: traced abstractly (shapes and dtypes), not compiled
    inits = {"sac": sac.init_state, "td3": td3.init_state}
    states = {
        name: jax.eval_shape(lambda k, s, name=name: inits[name](k, s, configs[name]),
                             jax.random.key(0), small_scenario)
        for name in inits
    }  # fmt: skip
    for name, state in states.items():
        leaves = jax.tree.leaves(state, is_leaf=lambda x: x is None)
        assert leaves and not any(leaf is None for leaf in leaves), name
        for field in dataclasses.fields(state.learner):
            assert getattr(state.learner, field.name) is not None, (name, field.name)
        assert state.params is state.learner.actor_params
        assert state.buffer.obs.channel.shape == (configs[name].capacity, 4) == (200, 4)
    assert type(states["sac"].learner) is sac.SACLearner
    assert type(states["td3"].learner) is td3.TD3Learner
    assert sac.SACLearner is not td3.TD3Learner
    sac_fields = {f.name for f in dataclasses.fields(sac.SACLearner)}
    td3_fields = {f.name for f in dataclasses.fields(td3.TD3Learner)}
    assert {"log_alpha", "alpha_opt"} <= sac_fields - td3_fields
    assert {"target_actor_params"} <= td3_fields - sac_fields


#: Two values of every traceable setting of each agent (short runs, training from step 20).
TRACED = {
    "sac": (agents.SACConfig(total_steps=120, log_every=40, learning_starts=20, batch_size=32),
            {"learning_rate": [3e-4, 1e-3], "tau": [0.005, 0.05], "gamma": [0.99, 0.9],
             "reward_scale": [1.0, 0.5]}),
    "td3": (agents.TD3Config(total_steps=120, log_every=40, learning_starts=20, batch_size=32),
            {"learning_rate": [1e-3, 3e-3], "tau": [0.005, 0.05], "gamma": [0.99, 0.9],
             "reward_scale": [1.0, 0.5], "exploration_noise": [0.1, 0.3],
             "target_policy_noise": [0.2, 0.1], "target_noise_clip": [0.5, 0.3]}),
}  # fmt: skip


@pytest.mark.slow  # compiles the batched trainer with traced settings, then two single runs
@pytest.mark.parametrize("name", sorted(TRACED))
def test_traced_hyperparameters_compile_once_and_equal_single_runs(name, small_scenario):
    config, values = TRACED[name]
    assert set(values) == set(agents.get_agent(name).traceable)  # every one of them
    offpolicy_checks.check_traced_hyperparameters_equal_single_runs(small_scenario, config, values)


@pytest.mark.parametrize("name", sorted(TRACED))
def test_only_arithmetic_settings_are_traceable(name, small_scenario):
    spec = agents.get_agent(name)
    floats = {f.name for f in dataclasses.fields(spec.config_type) if f.type in ("float", float)}
    assert set(spec.traceable) <= floats and "learning_rate" in spec.traceable
    with pytest.raises(ValueError, match="batch_size.*not a traceable setting"):
        agents.train_many(jax.random.split(jax.random.key(0), 2), small_scenario,
                          TRACED[name][0], hyperparameters={"batch_size": [32, 64]})  # fmt: skip
