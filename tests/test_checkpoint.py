"""Checkpoints (sc3jax.agents.checkpoint) for every agent: save → load gives the same train
state and the same actions, for one agent and a seed batch; format 1 (PPO) still loads."""

import dataclasses
import functools
import hashlib
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import agents
from sc3jax.agents import checkpoint
from sc3jax.loop import env
from sc3jax.loop.scenario import paper_scenario

CONFIGS = {
    "ppo": agents.PPOConfig(normalize_obs=True, num_envs=2, hidden=32),
    "sac": agents.SACConfig(total_steps=64, log_every=32, hidden=32),
    "td3": agents.TD3Config(total_steps=64, log_every=32, hidden=32, num_envs=2),
}


@pytest.fixture(scope="module")
def scenario():
    return paper_scenario(B_max=40e3, horizon=10)


@pytest.fixture(scope="module")
def obs(scenario):
    return jax.jit(jax.vmap(env.reset, (0, None)))(jax.random.split(jax.random.key(9), 8),
                                                   scenario)[1]  # fmt: skip


def _perturbed(state, seed):
    """Every float leaf moved off its initial value, every int leaf counted up, a new key:
    a round trip that restored the template would show."""
    leaves, tree = jax.tree.flatten(state.replace(key=jax.random.key_data(state.key)))
    rng = np.random.default_rng(seed)
    out = []
    for x in leaves:
        x = np.asarray(x)
        if np.issubdtype(x.dtype, np.floating):
            x = x + rng.normal(0.0, 0.5, x.shape).astype(x.dtype)
        elif np.issubdtype(x.dtype, np.integer):
            x = x + rng.integers(1, 5, x.shape).astype(x.dtype)
        out.append(jnp.asarray(x))
    state = jax.tree.unflatten(tree, out)
    return state.replace(key=jax.random.wrap_key_data(state.key))


def _assert_same_state(a, b):
    a = a.replace(key=jax.random.key_data(a.key))
    b = b.replace(key=jax.random.key_data(b.key))
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@functools.partial(jax.jit, static_argnums=1)
def _act(state, config, obs):
    return agents.make_actor(state, config)(obs)


def _actions(state, config, obs):
    """The deterministic actions (one compiled program per config and state structure)."""
    return np.asarray(_act(state, config, obs))


# PPO in the fast tier; SAC and TD3 (the same save/load code, other templates) in the slow one
@pytest.mark.parametrize(
    "algo", ["ppo", *(pytest.param(a, marks=pytest.mark.slow) for a in ("sac", "td3"))]
)
def test_round_trip(tmp_path, scenario, obs, algo):
    config = CONFIGS[algo]
    state = _perturbed(agents.get_agent(algo).init_state(jax.random.key(1), scenario, config), 1)
    path = checkpoint.save(tmp_path / algo, state, config, scenario)
    meta = json.loads((path / "meta.json").read_text())
    assert (meta["format_version"], meta["batch"]) == (checkpoint.FORMAT_VERSION, 0)
    assert sorted(meta["sha256"]) == ["config.json", "scenario.json", "state.msgpack"]
    stored = json.loads((path / "config.json").read_text())
    assert stored == {"agent": algo, "fields": dataclasses.asdict(config)}
    loaded, loaded_config, loaded_scenario = checkpoint.load(path)
    assert loaded_config == config and type(loaded_config) is type(config)
    assert loaded_scenario.to_dict() == scenario.to_dict()
    _assert_same_state(loaded, state)
    a = _actions(state, config, obs)
    np.testing.assert_array_equal(_actions(loaded, loaded_config, obs), a)
    assert np.ptp(a) > 0.1  # the perturbed actor acts non-trivially


@pytest.mark.slow  # a vmapped initialisation, op by op
def test_seed_batch_round_trip(tmp_path, scenario, obs):
    config = CONFIGS["ppo"]
    spec = agents.spec_of(config)
    keys = jax.random.split(jax.random.PRNGKey(2), 2)
    batch = _perturbed(jax.vmap(lambda k: spec.init_state(k, scenario, config))(keys), 2)
    assert agents.num_agents(batch) == 2
    path = checkpoint.save(tmp_path / "batch", batch, config, scenario)
    assert json.loads((path / "meta.json").read_text())["batch"] == 2
    loaded, _, _ = checkpoint.load(path)
    assert agents.num_agents(loaded) == 2
    _assert_same_state(loaded, batch)
    acts = [_actions(agents.select_agent(loaded, i), config, obs) for i in range(2)]
    for i in range(2):
        np.testing.assert_array_equal(acts[i], _actions(agents.select_agent(batch, i), config,
                                                        obs))  # fmt: skip
    assert not np.allclose(acts[0], acts[1])


@pytest.mark.slow  # another PPO template and actor compilation
def test_format_1_loads_as_ppo(tmp_path, scenario, obs):
    """A format-1 checkpoint (PPO only: config.json holds the fields, meta version 1)."""
    config = CONFIGS["ppo"]
    state = _perturbed(agents.get_agent("ppo").init_state(jax.random.key(3), scenario, config), 3)
    path = checkpoint.save(tmp_path / "v1", state, config, scenario)
    (path / "config.json").write_text(json.dumps(dataclasses.asdict(config)))
    (path / "meta.json").write_text(json.dumps({"format_version": 1, "batch": 0}))
    loaded, loaded_config, _ = checkpoint.load(path)
    assert loaded_config == config and type(loaded_config) is agents.PPOConfig
    _assert_same_state(loaded, state)
    np.testing.assert_array_equal(_actions(loaded, config, obs), _actions(state, config, obs))


def test_bad_checkpoints(tmp_path, scenario):
    config = CONFIGS["ppo"]
    state = agents.get_agent("ppo").init_state(jax.random.key(4), scenario, config)
    path = checkpoint.save(tmp_path / "c", state, config, scenario)
    (path / "meta.json").write_text(json.dumps({"format_version": 99, "batch": 0}))
    with pytest.raises(ValueError, match="format_version 99"):
        checkpoint.load(path)
    (path / "meta.json").write_text("{not json")
    with pytest.raises(ValueError, match="unreadable"):
        checkpoint.load(path)
    (path / "meta.json").unlink()
    with pytest.raises(ValueError, match="missing meta.json"):
        checkpoint.load(path)
    assert not [p for p in path.iterdir() if ".tmp" in p.name]  # atomic: nothing left over


def test_corrupted_or_mismatched_checkpoints_are_refused_naming_the_file(tmp_path, scenario):
    config = CONFIGS["ppo"]
    state = agents.get_agent("ppo").init_state(jax.random.key(5), scenario, config)
    path = checkpoint.save(tmp_path / "c", state, config, scenario)
    meta = json.loads((path / "meta.json").read_text())
    assert meta["format_version"] == 3 and meta["versions"]["jax"] == jax.__version__
    # one flipped byte in the parameters
    data = bytearray((path / "state.msgpack").read_bytes())
    data[len(data) // 2] ^= 0x01
    (path / "state.msgpack").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"state.msgpack: its contents do not match"):
        checkpoint.load(path)
    # a config edited to another network (its hash updated too): the shapes give it away
    path = checkpoint.save(tmp_path / "d", state, config, scenario)
    stored = json.loads((path / "config.json").read_text())
    stored["fields"]["hidden"] = 16
    text = json.dumps(stored).encode()
    (path / "config.json").write_bytes(text)
    meta = json.loads((path / "meta.json").read_text())
    meta["sha256"]["config.json"] = hashlib.sha256(text).hexdigest()
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"state.msgpack: .* has shape .* config.json gives"):
        checkpoint.load(path)
    # an unknown field, truncated state bytes (without a recorded hash), other versions
    stored["fields"]["bogus"] = 1
    (path / "config.json").write_text(json.dumps(stored))
    del meta["sha256"]
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"config.json: not an agent config"):
        checkpoint.load(path)
    path = checkpoint.save(tmp_path / "e", state, config, scenario)
    meta = json.loads((path / "meta.json").read_text())
    (path / "state.msgpack").write_bytes((path / "state.msgpack").read_bytes()[:100])
    (path / "meta.json").write_text(json.dumps({**meta, "sha256": {}}))
    with pytest.raises(ValueError, match=r"state.msgpack: unreadable"):
        checkpoint.load(path)
    path = checkpoint.save(tmp_path / "f", state, config, scenario)
    meta = json.loads((path / "meta.json").read_text())
    (path / "meta.json").write_text(json.dumps({**meta, "versions": {"jax": "0.0.1"}}))
    with pytest.warns(UserWarning, match=r"written by other versions \{'jax': '0.0.1'\}"):
        checkpoint.load(path)
