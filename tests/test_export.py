"""The NumPy-only actor export (sc3jax.deploy.export, paper §III-E deployment) matches the
deterministic actor of every agent: PPO (both networks, allocation and scheduling), SAC, TD3."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import agents, paper_scenario
from sc3jax.agents import networks, ppo
from sc3jax.agents.normalization import RunningStats
from sc3jax.deploy.export import export_actor_npz, numpy_actor, numpy_observation
from sc3jax.loop import env
from sc3jax.loop.env import Observation


@pytest.fixture(scope="module")
def scenario():
    return paper_scenario()


def _params(key, network, sizes, K):
    """Random-init params with a larger policy head, so actions spread over [−1, 1]."""
    params = jax.jit(networks.init_params, static_argnums=(1, 2, 3))(key, network, tuple(sizes), K)
    out = params["params"]["actor"]["out"]
    out = {**out, "kernel": 150.0 * out["kernel"], "bias": 0.2 * jnp.arange(K, dtype=jnp.float32)}
    return {"params": {**params["params"], "actor": {**params["params"]["actor"], "out": out}}}


def _observations(key, sizes, batch=64):
    ks = jax.random.split(key, 3)
    loc, scale = (1.0, 0.0, 0.5), (1.0, 2.0, 1.0)
    return Observation(
        *(
            m + s * jax.random.normal(k, (batch, n))
            for k, n, m, s in zip(ks, sizes, loc, scale, strict=True)
        )
    )


def _stats(key, sizes):
    ks = jax.random.split(key, 6)
    mean = Observation(*(jax.random.normal(k, (n,)) for k, n in zip(ks[:3], sizes, strict=True)))
    var = Observation(
        *(jnp.exp(jax.random.normal(k, (n,))) for k, n in zip(ks[3:], sizes, strict=True))
    )
    return RunningStats(mean, var, jnp.asarray(100.0))


@pytest.mark.parametrize(
    ("network", "normalize_obs"),
    [pytest.param("three_path", False, marks=pytest.mark.slow),  # three_path: the next test
     pytest.param("mlp", True, marks=pytest.mark.slow),  # ~6 s; the fast tier: the next test
     pytest.param("three_path", True, marks=pytest.mark.slow),
     pytest.param("mlp", False, marks=pytest.mark.slow)],
)  # fmt: skip
def test_numpy_actor_matches_policy_action(tmp_path, scenario, network, normalize_obs):
    sizes, K = env.observation_sizes(scenario), scenario.num_sensors
    k_p, k_o, k_s = jax.random.split(jax.random.key(1), 3)
    config = ppo.PPOConfig(network=network, normalize_obs=normalize_obs, obs_clip=3.0)
    params = _params(k_p, network, sizes, K)
    stats = _stats(k_s, sizes) if normalize_obs else None
    obs = _observations(k_o, sizes)
    state = ppo.init_state(jax.random.key(0), scenario, config).replace(params=params)
    if stats is not None:
        state = state.replace(obs_stats=stats)
    path = export_actor_npz(state, config, tmp_path / "actor.npz")
    act = numpy_actor(path)
    got = act(tuple(np.asarray(x) for x in obs))
    want = np.asarray(ppo.policy_action(params, obs, config, stats))
    assert got.shape == (64, K)
    assert np.mean(np.abs(want) == 1) > 0.05 and np.mean(np.abs(want) < 0.9) > 0.3  # spread
    np.testing.assert_allclose(got, want, atol=5e-6, rtol=0)
    # one unbatched observation, as a dict; only the actor was written
    one = {g: np.asarray(x[0]) for g, x in zip(env.Observation._fields, obs, strict=True)}
    np.testing.assert_allclose(act(one), want[0], atol=5e-6, rtol=0)
    with np.load(path) as data:
        assert not any("critic" in k or "log_std" in k for k in data.files)
        assert str(data["meta/network"]) == network and int(data["meta/action_dim"]) == K


def test_export_from_train_state_needs_no_jax(tmp_path, scenario):
    config = ppo.PPOConfig(normalize_obs=True)
    state = ppo.init_state(jax.random.key(0), scenario, config)
    sizes, K = env.observation_sizes(scenario), scenario.num_sensors
    state = state.replace(
        params=_params(jax.random.key(2), "three_path", sizes, K),
        obs_stats=_stats(jax.random.key(3), sizes),
    )
    path = export_actor_npz(state, config, tmp_path / "actor")  # no ".npz" appended
    assert path.exists()
    # the hub's observation, in NumPy, equals env.observe
    st, obs = env.reset(jax.random.key(4), scenario)
    s = scenario
    groups = numpy_observation(st.h2, st.xhat, st.P, s.p, float(s.B_max), float(s.N0))
    for a, b in zip(groups, obs, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    want = np.asarray(agents.make_actor(state, config)(obs))
    # load sc3jax/deploy/export.py by file in a fresh interpreter where `import jax` fails
    code = (
        "import sys, importlib.util, numpy as np\n"
        "sys.modules['jax'] = None\n"
        f"spec = importlib.util.spec_from_file_location('export', {str(_export_file())!r})\n"
        "m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)\n"
        f"obs = [np.array(v) for v in {[list(map(float, np.asarray(x))) for x in obs]!r}]\n"
        f"print(repr(m.numpy_actor({str(path)!r})(obs).tolist()))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    # float64 NumPy against the float32 JAX actor: agreement to float32 rounding
    np.testing.assert_allclose(np.array(eval(out.stdout)), want, atol=5e-6, rtol=0)


def _export_file():
    import sc3jax.deploy.export

    return sc3jax.deploy.export.__file__


def _spread_offpolicy(state, scale=100.0):
    """An off-policy train state whose actor's output layer is scaled (actions spread)."""
    params = state.learner.actor_params
    out = params["params"]["head"]["out"]
    out = {**out, "kernel": scale * out["kernel"]}
    params = {"params": {**params["params"], "head": {**params["params"]["head"], "out": out}}}
    return state.replace(learner=state.learner.replace(actor_params=params))


@pytest.mark.parametrize(
    ("algo", "output"),
    [("sac", "tanh_mean"), pytest.param("td3", "tanh", marks=pytest.mark.slow)],
)
def test_numpy_actor_matches_offpolicy_actor(tmp_path, scenario, algo, output):
    """SAC (tanh of the Gaussian mean) and TD3 (tanh of the actor): the NumPy forward pass
    of the exported trunk and head matches the JAX deterministic actor."""
    sizes, K = env.observation_sizes(scenario), scenario.num_sensors
    config = agents.make_config(algo, total_steps=100, log_every=100)
    state = _spread_offpolicy(agents.get_agent(algo).init_state(jax.random.key(3), scenario,
                                                                 config))  # fmt: skip
    obs = _observations(jax.random.key(4), sizes)
    path = export_actor_npz(state, config, tmp_path / f"{algo}.npz")
    act = numpy_actor(path)
    assert (act.agent, act.network, act.action_dim) == (algo, "three_path", K)
    got = act(tuple(np.asarray(x) for x in obs))
    want = np.asarray(jax.jit(agents.make_actor(state, config))(obs))
    assert got.shape == (64, K) and np.mean(np.abs(want) > 0.5) > 0.2  # spread
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    with np.load(path) as data:
        assert str(data["meta/output"]) == output and not bool(data["meta/normalize_obs"])
        params = [k for k in data.files if k.startswith("params/")]
        assert params and all(k.startswith(("params/trunk/", "params/head/")) for k in params)
    with pytest.raises(ValueError, match="batched"):
        batch = jax.tree.map(lambda a: jnp.stack([a, a]), state)
        export_actor_npz(batch, config, tmp_path / "batch.npz")


@pytest.mark.slow  # compiles the scheduling actor
def test_numpy_actor_scheduling_mask(tmp_path, scenario):
    """A PPO scheduling agent exports as a 0/1 mask (logits > 0), equal to policy_action."""
    sizes, K = env.observation_sizes(scenario), scenario.num_sensors
    config = ppo.PPOConfig(action="scheduling", normalize_obs=True)
    state = ppo.init_state(jax.random.key(0), scenario, config).replace(
        params=_params(jax.random.key(5), "three_path", sizes, K),
        obs_stats=_stats(jax.random.key(6), sizes),
    )
    obs = _observations(jax.random.key(7), sizes)
    path = export_actor_npz(state, config, tmp_path / "sched.npz")
    act = numpy_actor(path)
    assert (act.agent, act.action_dim) == ("ppo", K)
    got = act(tuple(np.asarray(x) for x in obs))
    want = np.asarray(ppo.policy_action(state.params, obs, config, state.obs_stats))
    assert set(np.unique(want)) == {0.0, 1.0}
    np.testing.assert_array_equal(got, want)
    with np.load(path) as data:
        assert str(data["meta/output"]) == "mask"
