"""Action maps and auto-reset (sc3jax.loop.wrappers, model §1.2, §1.10): the composed
trainer step equals the hand-written composition bit for bit, the scheduling action map,
and the cached `agent_step`."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax.agents.core import FAST_COMPILE
from sc3jax.loop import env, wrappers
from sc3jax.loop.scenario import paper_scenario

_reset = jax.jit(env.reset)


def _assert_tree_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _by_hand(key, state, action, s):
    """The pre-wrapper composition (env.step_autoreset): B from eq. B_k, env.step_bandwidth
    with the first half of split(key), env.reset with the second, picked where done."""
    k_step, k_reset = jax.random.split(key)
    B = wrappers.action_to_bandwidth(action, s.B_max)
    nxt, obs, reward, done, info = env.step_bandwidth(k_step, state, B, s)
    rs, ro = env.reset(k_reset, s)
    pick = lambda a, b: jnp.where(done, a, b)  # noqa: E731
    info = {**info, "final_obs": obs}
    return jax.tree.map(pick, rs, nxt), jax.tree.map(pick, ro, obs), reward, done, info


# --------------------------------------------------------------------------- action maps


def test_action_to_bandwidth():
    B_max = 50e3
    a2b = jax.jit(wrappers.action_to_bandwidth)
    np.testing.assert_allclose(a2b(-jnp.ones(4), B_max), B_max / 4)
    np.testing.assert_allclose(a2b(-5 * jnp.ones(3), B_max), B_max / 3)
    np.testing.assert_allclose(a2b(jnp.zeros(4), B_max), B_max / 4)
    np.testing.assert_allclose(a2b(jnp.asarray([5.0, -1.0, -1.0, -1.0]), B_max), [B_max, 0, 0, 0])
    # clipped to [−1, 1] before the shares: [2, 0, −3, 0] → weights [2, 1, 0, 1]
    np.testing.assert_allclose(
        a2b(jnp.asarray([2.0, 0.0, -3.0, 0.0]), B_max), np.array([2, 1, 0, 1]) / 4 * B_max
    )
    a = jax.random.uniform(jax.random.key(0), (1000, 4), minval=-2, maxval=2)
    a = a.at[0].set(-1.0)
    B = np.asarray(a2b(a, B_max))
    assert B.shape == (1000, 4) and np.all(B >= 0) and np.all(np.isfinite(B))
    np.testing.assert_allclose(B.sum(-1), B_max, rtol=1e-5)
    np.testing.assert_allclose(B[0], B_max / 4)
    # gradients of the share map are finite at the all −1 corner as well
    g = jax.jit(jax.grad(lambda x: a2b(x, B_max)[0]))(-jnp.ones(4))
    assert np.all(np.isfinite(np.asarray(g)))


def test_schedule_to_bandwidth():
    s2b = jax.jit(wrappers.schedule_to_bandwidth)
    np.testing.assert_allclose(s2b(jnp.array([1.0, 0.0, 1.0, 1.0]), 60e3), [20e3, 0, 20e3, 20e3],
                               rtol=1e-6)  # fmt: skip
    np.testing.assert_allclose(s2b(jnp.zeros(4), 60e3), 0.0)
    np.testing.assert_allclose(s2b(jnp.array([0.0, 1.0, 0.0, 0.0]), 50e3), [0, 50e3, 0, 0])
    # Every non-empty schedule meets the budget exactly; batched masks.
    masks = jnp.asarray([[(i >> k) & 1 for k in range(4)] for i in range(16)], jnp.float32)
    B = s2b(masks, 40e3)
    total = np.asarray(B.sum(-1))
    np.testing.assert_allclose(total[1:], 40e3, rtol=1e-6)
    assert total[0] == 0.0 and np.all(np.asarray(B) >= 0)


def test_action_map_registry():
    assert set(wrappers.ACTION_MAPS) == {"allocation", "scheduling"}
    assert wrappers.get_action_map("allocation") is wrappers.action_to_bandwidth
    assert wrappers.get_action_map("scheduling") is wrappers.schedule_to_bandwidth
    with pytest.raises(ValueError, match="allocation.*scheduling"):
        wrappers.get_action_map("discrete")


# --------------------------------------------------------------------------- composition


def test_composed_autoreset_step_is_bit_identical_to_the_hand_composition():
    """with_auto_reset(with_action_map(action_to_bandwidth)) and agent_step("allocation",
    auto_reset=True) equal step_bandwidth + reset by hand (k_step, k_reset = split(key)),
    leaf for leaf, through truncations (horizon 3) and terminations (10 kHz)."""
    composed = wrappers.with_auto_reset(wrappers.with_action_map(wrappers.action_to_bandwidth))
    named = wrappers.agent_step("allocation", auto_reset=True)
    on_bandwidth = wrappers.with_auto_reset(env.step_bandwidth)  # was step_bandwidth_autoreset

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def run(key, state, action, s):
        B = wrappers.action_to_bandwidth(action, s.B_max)
        return (composed(key, state, action, s), named(key, state, action, s),
                on_bandwidth(key, state, B, s), _by_hand(key, state, action, s))  # fmt: skip

    # horizon 3: truncations; 10 kHz with a low threshold: terminations (same statics, one
    # compilation)
    for s in (paper_scenario(horizon=3), paper_scenario(B_max=10e3, cost_threshold=1e-6,
                                                       horizon=3)):  # fmt: skip
        state, _ = _reset(jax.random.key(0), s)
        dones, terminated = [], []
        for i in range(7):
            action = jax.random.uniform(jax.random.key(50 + i), (4,), minval=-1.5, maxval=1.5)
            *outs, ref = run(jax.random.key(100 + i), state, action, s)
            for out in outs:
                _assert_tree_equal(out, ref)
            dones.append(bool(ref[3]))
            terminated.append(bool(ref[4]["terminated"]))
            state = ref[0]
        assert any(dones) and not all(dones)
    assert any(terminated)


def test_vmapped_autoreset_equals_the_per_environment_one_bit_for_bit():
    """`vmapped_agent_step` (fresh episodes drawn only in cycles where one ended) equals
    vmap(agent_step(auto_reset=True)) leaf for leaf, through cycles where no environment
    and where some end (horizon 5; early terminations at 10 kHz with a threshold of 2)."""
    per_env = jax.vmap(wrappers.agent_step("allocation", auto_reset=True), (0, 0, 0, None))
    batched = wrappers.vmapped_agent_step("allocation")

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def run(keys, states, actions, s):
        return per_env(keys, states, actions, s), batched(keys, states, actions, s)

    s = paper_scenario(B_max=10e3, cost_threshold=2.0, horizon=5, unstable_steps=2)
    states, _ = jax.vmap(_reset, (0, None))(jax.random.split(jax.random.key(0), 6), s)
    done_counts = set()
    for i in range(10):
        keys = jax.random.split(jax.random.key(200 + i), 6)
        actions = jax.random.uniform(jax.random.key(300 + i), (6, 4), minval=-1.0, maxval=1.0)
        ref, got = run(keys, states, actions, s)
        _assert_tree_equal(got, ref)
        done_counts.add(int(ref[3].sum()))
        states = ref[0]
    assert 0 in done_counts and done_counts - {0, 6}  # both branches of the cond


def test_autoreset_resets_where_done():
    """The pre-reset observation is in info["final_obs"]; where done, the state is a fresh
    episode (t = 0, x̂ = 0, P = P1), else the stepped one (the trainers' contract)."""
    s = paper_scenario(horizon=3)
    state, obs = _reset(jax.random.key(0), s)
    action = jnp.asarray([0.5, -0.2, 0.1, 0.9])
    step_auto = wrappers.agent_step("allocation", auto_reset=True)

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def both(key, state):
        k_step, k_reset = jax.random.split(key)
        return (step_auto(key, state, action, s), wrappers.step(k_step, state, action, s),
                env.reset(k_reset, s))  # fmt: skip

    dones = []
    for i in range(7):
        (new_state, new_obs, r, done, info), ref, (rs, ro) = both(jax.random.key(100 + i), state)
        ref_state, ref_obs, ref_r, ref_done, _ = ref
        assert float(r) == float(ref_r) and bool(done) == bool(ref_done)
        # final_obs is the pre-reset observation
        for a, b in zip(info["final_obs"], ref_obs, strict=True):
            np.testing.assert_array_equal(a, b)
        if bool(done):
            expect_state, expect_obs = rs, ro
            assert int(new_state.t) == 0 and not bool(new_state.diverged)
            np.testing.assert_array_equal(new_state.xhat, 0.0)
            np.testing.assert_array_equal(new_state.P, s.P1)
        else:
            expect_state, expect_obs = ref_state, ref_obs
            assert int(new_state.t) == int(state.t) + 1
        _assert_tree_equal(new_state, expect_state)
        _assert_tree_equal(tuple(new_obs), tuple(expect_obs))
        dones.append(bool(done))
        state = new_state
    assert dones == [False, False, True, False, False, True, False]


def test_scheduling_step_is_step_bandwidth_of_the_schedule():
    """agent_step("scheduling"): B = schedule_to_bandwidth(mask, B_max) into step_bandwidth
    (the empty schedule included), with and without auto-reset."""
    s = paper_scenario(B_max=40e3, horizon=2)
    sched = wrappers.agent_step("scheduling")
    sched_auto = wrappers.agent_step("scheduling", auto_reset=True)
    masks = jnp.asarray([[1, 0, 1, 1], [0, 0, 0, 0], [1, 1, 1, 1], [0, 1, 0, 0]], jnp.float32)

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def run(key, state, mask):
        B = wrappers.schedule_to_bandwidth(mask, s.B_max)
        hand_auto = wrappers.with_auto_reset(
            lambda k, st, b, sc: env.step_bandwidth(k, st, b, sc))(key, state, B, s)  # fmt: skip
        return (sched(key, state, mask, s), env.step_bandwidth(key, state, B, s),
                sched_auto(key, state, mask, s), hand_auto)  # fmt: skip

    state, _ = _reset(jax.random.key(3), s)
    for i, mask in enumerate(masks):
        got, ref, got_auto, ref_auto = run(jax.random.key(30 + i), state, mask)
        _assert_tree_equal(got, ref)
        _assert_tree_equal(got_auto, ref_auto)
        B = np.asarray(got[4]["bandwidth"])
        if mask.sum() == 0:
            np.testing.assert_array_equal(B, 0.0)
            np.testing.assert_array_equal(got[4]["throughput"], 0.0)
        else:
            np.testing.assert_allclose(B.sum(), 40e3, rtol=1e-6)
            np.testing.assert_array_equal(B == 0, np.asarray(mask) == 0)
        state = got_auto[0]


# --------------------------------------------------------------------------- agent_step


def test_agent_step_is_cached():
    """The same function object for the same arguments (jit caches key on it)."""
    for action in ("allocation", "scheduling"):
        for auto in (False, True):
            assert wrappers.agent_step(action, auto) is wrappers.agent_step(action, auto)
            assert wrappers.agent_step(action, auto_reset=auto) is wrappers.agent_step(
                action, auto_reset=auto)  # fmt: skip
    assert wrappers.agent_step("allocation", True) is not wrappers.agent_step("allocation", False)
    assert wrappers.agent_step("scheduling") is not wrappers.agent_step("allocation")
    assert wrappers.step is wrappers.agent_step("allocation")
    with pytest.raises(ValueError, match="action"):
        wrappers.agent_step("discrete")


def test_agent_step_is_cached_whatever_the_spelling():
    assert wrappers.agent_step() is wrappers.agent_step("allocation")
    assert wrappers.agent_step("allocation", True) is wrappers.agent_step(
        "allocation", auto_reset=True)  # fmt: skip
    assert wrappers.step is wrappers.agent_step("allocation", auto_reset=False)
