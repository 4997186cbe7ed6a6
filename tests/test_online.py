"""The online allocator (sc3jax.deploy.online, paper §III-E) against the simulated loop of
`env.step_bandwidth`, for PPO (allocation and scheduling), SAC and TD3."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import agents, paper_scenario
from sc3jax.agents import checkpoint, networks, ppo
from sc3jax.deploy.online import OnlineAllocator, update_fn
from sc3jax.loop import control, env, wrappers
from sc3jax.schemes import actor_scheme


@pytest.fixture(scope="module")
def setup():
    s = paper_scenario()
    config = ppo.PPOConfig()
    sizes, K = env.observation_sizes(s), s.num_sensors
    init = jax.jit(networks.init_params, static_argnums=(1, 2, 3))
    params = init(jax.random.key(7), "three_path", sizes, K)
    out = params["params"]["actor"]["out"]
    big = {**out, "kernel": 100.0 * out["kernel"]}  # actions spread over [−1, 1]
    params = {"params": {**params["params"], "actor": {**params["params"]["actor"], "out": big}}}
    # jitted: the train state op by op is a hundred small compilations; its own initial
    # parameters, replaced, are dead code there (not compiled again)
    state = jax.jit(lambda key, s, p: ppo.init_state(key, s, config).replace(params=p))(
        jax.random.key(0), s, params
    )
    return s, config, params, OnlineAllocator(state, config, s)


def _reference(s, config, params):
    """One simulated cycle: the drl scheme's B, env.step_bandwidth, and the readings ỹ the
    hub would decode for that cycle's noise (NaN where the link carries nothing)."""
    scheme = actor_scheme(lambda obs: ppo.policy_action(params, obs, config))

    @jax.jit
    def cycle(key, state):
        B = scheme(None, state, s)
        k_meas, _, _ = jax.random.split(key, 3)
        z = jax.random.normal(k_meas, (s.num_sensors,), state.x.dtype)
        _, pi = env.link_precision(B, state, s)
        y = jnp.where(pi > 0, s.C @ state.x + z / jnp.sqrt(jnp.where(pi > 0, pi, 1.0)), jnp.nan)
        new, _, _, _, info = env.step_bandwidth(key, state, B, s)
        return B, y, new, info

    return cycle


def test_allocator_reproduces_the_simulated_loop(setup):
    s, config, params, alloc = setup
    cycle = _reference(s, config, params)
    state, _ = jax.jit(env.reset)(jax.random.key(0), s)
    alloc.reset()
    keys = jax.random.split(jax.random.key(1), s.horizon)
    for t, k in enumerate(keys):
        B_ref, y, new, info = cycle(k, state)
        xhat, P = alloc.twin
        np.testing.assert_allclose(xhat, state.xhat, rtol=1e-4, atol=1e-4, err_msg=f"t={t}")
        np.testing.assert_allclose(P, state.P, rtol=1e-4, atol=1e-4, err_msg=f"t={t}")
        B = alloc.allocate(np.asarray(state.h2))
        np.testing.assert_allclose(B, B_ref, rtol=1e-4, err_msg=f"t={t}")
        u = alloc.update(np.asarray(y), B, np.asarray(state.h2))
        assert u.shape == (s.num_inputs,)
        np.testing.assert_allclose(
            u @ np.asarray(s.R) @ u, info["input_cost"], rtol=1e-3, atol=1e-7
        )
        state = new
    assert np.ptp(np.asarray(B_ref)) > 1e3  # the actor does not split equally
    np.testing.assert_allclose(alloc.twin[0], state.xhat, rtol=1e-4, atol=1e-4)


def test_whitened_update_matches_env_step_exactly(setup):
    s, config, params, alloc = setup
    state, _ = jax.jit(env.reset)(jax.random.key(3), s)
    alloc.reset()
    key = jax.random.key(4)
    B = alloc.allocate(np.asarray(state.h2))

    @jax.jit  # the simulated cycle's whitened innovation and step (op by op: ~60 compilations)
    def reference(key, state, B):
        D, pi = env.link_precision(B, state, s)
        z = jax.random.normal(jax.random.split(key, 3)[0], (s.num_sensors,))
        innovation_w = jnp.sqrt(pi) * (s.C @ (state.x - state.xhat)) + z
        return innovation_w, env.step_bandwidth(key, state, B, s)[0]

    innovation_w, new = reference(key, state, jnp.asarray(B))
    alloc.update_whitened(np.asarray(innovation_w), B, np.asarray(state.h2))
    np.testing.assert_allclose(alloc.twin[0], new.xhat, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(alloc.twin[1], new.P, rtol=1e-5, atol=1e-6)


def test_missing_and_silent_readings_are_ignored(setup):
    s, _, _, alloc = setup
    xhat, P = np.asarray([0.3, -0.2, 0.1, 0.5], np.float32), np.asarray(s.P1)
    h2 = np.asarray(s.g)
    B = np.full(4, float(s.B_max) / 4, np.float32)
    y = np.asarray([1.0, -0.5, 0.2, 0.7], np.float32)
    u, xn, Pn, info = update_fn(s, xhat, P, y, B, h2)
    assert np.all(np.asarray(info["precision"]) > 0)
    # a NaN reading = that sensor not measured: exactly the Kalman update with π_0 = 0
    y_nan = y.copy()
    y_nan[0] = np.nan
    u1, xn1, Pn1, info1 = update_fn(s, xhat, P, y_nan, B, h2)
    pi = np.asarray(info["precision"]).copy()
    pi[0] = 0.0
    innov = np.sqrt(pi) * (y - np.asarray(s.C) @ xhat)
    innov[0] = 0.0
    x_post, P_post = control.kalman_update(xhat, P, s.C, pi, innov)
    np.testing.assert_allclose(info1["x_post"], x_post, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(info1["P_post"], P_post, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(u1, -np.asarray(s.G) @ np.asarray(x_post), rtol=1e-5, atol=1e-7)
    assert np.all(np.isfinite(np.asarray(xn1))) and not np.allclose(xn1, xn)
    # B_0 = 0: the reading of sensor 0 is ignored whatever it holds (NaN included)
    B0 = B.copy()
    B0[0] = 0.0
    y_big = y.copy()
    y_big[0] = 1e6
    outs = [update_fn(s, xhat, P, yy, B0, h2) for yy in (y, y_nan, y_big)]
    assert float(outs[0][3]["precision"][0]) == 0.0
    for o in outs[1:]:
        np.testing.assert_array_equal(o[0], outs[0][0])
        np.testing.assert_array_equal(o[2], outs[0][2])
    np.testing.assert_array_equal(outs[0][2], Pn1)  # same as the NaN reading at B_0 > 0


def test_cycle_fuses_update_and_allocate(setup):
    s, _, _, alloc = setup
    h2, h2_next = np.asarray(s.g), 2.0 * np.asarray(s.g)
    y = np.asarray([1.0, np.nan, 0.2, 0.7], np.float32)
    alloc.reset()
    B = alloc.allocate(h2)
    u, B_next = alloc.cycle(y, B, h2, h2_next)
    twin = alloc.twin
    alloc.reset()
    u2 = alloc.update(y, alloc.allocate(h2), h2)
    np.testing.assert_allclose(u, u2, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(B_next, alloc.allocate(h2_next), rtol=1e-6)
    np.testing.assert_allclose(twin[1], alloc.twin[1], rtol=1e-6)


def test_info_matches_the_functional_update(setup):
    """The allocator's packed info unpacks to update_fn's info, after update and cycle."""
    s, _, _, alloc = setup
    h2 = np.asarray(s.g)
    y = np.asarray([0.3, np.nan, -0.2, 0.7], np.float32)
    alloc.reset()
    assert alloc.info == {}
    xhat, P = alloc.twin
    B = alloc.allocate(h2)
    *_, ref = update_fn(s, jnp.asarray(xhat), jnp.asarray(P), y, B, h2)
    for step in (lambda: alloc.update(y, B, h2), lambda: alloc.cycle(y, B, h2, h2)):
        alloc.reset()
        step()
        assert set(alloc.info) == set(ref)
        for k, v in ref.items():
            assert alloc.info[k].shape == np.shape(v), k
            # update_fn op by op vs the allocator's jitted cycle: float32 rounding (1.4e-6
            # relative seen on jax 0.9.2 for x_post)
            np.testing.assert_allclose(alloc.info[k], v, rtol=1e-5, atol=1e-9, err_msg=k)
    assert alloc.info["precision"][1] == 0.0  # the missing reading


@pytest.mark.slow  # a checkpoint round trip and the allocator's compilation
def test_from_checkpoint(tmp_path, setup):
    s, config, params, alloc = setup
    state = ppo.init_state(jax.random.key(0), s, config).replace(params=params)
    checkpoint.save(tmp_path / "one", state, config, s)
    h2 = np.asarray(s.g)
    loaded = OnlineAllocator.from_checkpoint(tmp_path / "one")
    alloc.reset()
    np.testing.assert_array_equal(loaded.allocate(h2), alloc.allocate(h2))
    with pytest.raises(ValueError, match="seed_index"):
        OnlineAllocator.from_checkpoint(tmp_path / "one", seed_index=1)
    batch = jax.tree.map(lambda a: jnp.stack([a, a]), state)
    with pytest.raises(ValueError, match="batched"):
        OnlineAllocator(batch, config, s)


@pytest.mark.slow  # a seed-batch checkpoint: its template is a vmapped init, op by op
def test_from_checkpoint_seed_index(tmp_path, setup):
    """A seed batch of two agents: seed_index picks one."""
    s, config, params, alloc = setup
    state = ppo.init_state(jax.random.key(0), s, config).replace(params=params)
    h2 = np.asarray(s.g)
    neg_params = jax.tree.map(lambda p: -p, params)
    neg_state = state.replace(params=neg_params)
    batch = jax.tree.map(lambda a, b: jnp.stack([a, b]), state, neg_state)
    checkpoint.save(tmp_path / "two", batch, config, s)
    second = OnlineAllocator.from_checkpoint(tmp_path / "two", seed_index=1)
    neg = OnlineAllocator(neg_state, config, s)
    np.testing.assert_array_equal(second.allocate(h2), neg.allocate(h2))
    alloc.reset()
    assert not np.allclose(neg.allocate(h2), alloc.allocate(h2))


def _spread_head(params, scale, bias=None):
    """Params with the actor's output layer scaled (and a bias), so that the deterministic
    actions spread (the initial policy head has gain 0.01)."""
    head = "actor" if "actor" in params["params"] else "head"
    out = params["params"][head]["out"]
    out = {**out, "kernel": scale * out["kernel"], "bias": out["bias"] if bias is None else bias}
    return {"params": {**params["params"], head: {**params["params"][head], "out": out}}}


def _check_allocator_is_the_scheme(alloc, state, config, s):
    """On the twin's reset prior and after one update, allocate(h2) is the agent's scheme on
    the state that the hub knows (x̂, P, h2)."""
    scheme = jax.jit(agents.agent_scheme(state, config))
    h2s = [np.asarray(s.g), np.asarray(s.g) * np.asarray([3.0, 0.1, 1.0, 0.5], np.float32)]
    alloc.reset()
    y = np.asarray([0.4, -0.3, 0.2, 0.9], np.float32)
    outs = []
    for h2 in h2s:
        xhat, P = alloc.twin
        known = env.EnvState(jnp.asarray(xhat), jnp.asarray(xhat), jnp.asarray(P),
                             jnp.asarray(h2), jnp.zeros((), jnp.int32),
                             jnp.zeros((), jnp.int32), jnp.zeros((), bool))  # fmt: skip
        B = alloc.allocate(h2)
        np.testing.assert_allclose(B, scheme(jax.random.key(0), known, s), rtol=1e-5, atol=1e-3)
        outs.append(B)
        alloc.update(y, B, h2)
    return outs


@pytest.mark.parametrize("algo", [pytest.param(a, marks=pytest.mark.slow) for a in ("sac", "td3")])
def test_offpolicy_allocator(algo, setup):
    """OnlineAllocator for SAC and TD3: the deterministic actor's eq. B_k allocation."""
    s = setup[0]
    config = agents.make_config(algo, total_steps=100, log_every=100)
    state = agents.get_agent(algo).init_state(jax.random.key(1), s, config)
    learner = state.learner.replace(actor_params=_spread_head(state.learner.actor_params, 100.0))
    state = state.replace(learner=learner)
    alloc = OnlineAllocator(state, config, s)
    assert alloc.policy_params is state.learner.actor_params
    for B in _check_allocator_is_the_scheme(alloc, state, config, s):
        np.testing.assert_allclose(B.sum(), float(s.B_max), rtol=1e-5)
        assert np.ptp(B) > 1e3  # not the equal split


@pytest.mark.slow  # compiles the scheduling policy's allocator
def test_scheduling_allocator(setup):
    """A PPO scheduling agent online: B is the schedule's equal split (0 for the others)."""
    s = setup[0]
    config = ppo.PPOConfig(action="scheduling")
    state = ppo.init_state(jax.random.key(2), s, config)
    bias = jnp.asarray([2.0, -2.0, 2.0, -2.0])  # logits: sensors 0 and 2 scheduled
    state = state.replace(params=_spread_head(state.params, 1.0, bias))
    alloc = OnlineAllocator(state, config, s)
    for B in _check_allocator_is_the_scheme(alloc, state, config, s):
        np.testing.assert_allclose(B, [float(s.B_max) / 2, 0, float(s.B_max) / 2, 0], rtol=1e-6)
    mask = ppo.policy_action(state.params, env.reset(jax.random.key(0), s)[1], config)
    np.testing.assert_array_equal(mask, [1.0, 0.0, 1.0, 0.0])
    np.testing.assert_allclose(wrappers.schedule_to_bandwidth(mask, s.B_max), B, rtol=1e-6)
