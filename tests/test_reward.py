"""The training reward (sc3jax.loop.reward, model §1.12): "sampled" is the environment's
reward, "expected" the per-cycle expected cost tr(SV) + tr(M P_t), both scaled; the
trainers use it as it is (the brax adapter's reward: tests/test_brax.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax.loop import env, reward, wrappers
from sc3jax.loop.scenario import paper_scenario


@pytest.fixture(scope="module")
def steps():
    """A few cycles of the paper scenario with random actions: (reward, info) per cycle."""
    s = paper_scenario(B_max=30e3)

    @jax.jit
    def run(key):
        state, _ = env.reset(key, s)

        def body(state, k):
            k_a, k_s = jax.random.split(k)
            a = jax.random.uniform(k_a, (4,), minval=-1.0, maxval=1.0)
            state, _, r, _, info = wrappers.step(k_s, state, a, s)
            return state, (r, info)

        return jax.lax.scan(body, state, jax.random.split(key, 8))[1]

    r, info = run(jax.random.key(0))
    return s, r, info


def test_cost_floor_is_trace_SV():
    s = paper_scenario()
    S, V = (np.asarray(a, np.float64) for a in (s.S, s.V))
    np.testing.assert_allclose(reward.cost_floor(s), np.trace(S @ V), rtol=1e-5)
    assert float(reward.cost_floor(s)) > 0


@pytest.mark.parametrize("scale", [1.0, 0.1])
def test_sampled_and_expected(steps, scale):
    s, r, info = steps
    floor = float(np.trace(np.asarray(s.S, np.float64) @ np.asarray(s.V, np.float64)))
    expected = floor + np.asarray(info["expected_cost"], np.float64)
    sampled_fn = reward.make_training_reward("sampled", scale, s)
    expected_fn = reward.make_training_reward("expected", scale, s)
    signal, cost = jax.vmap(sampled_fn)(r, info)
    np.testing.assert_allclose(signal, scale * np.asarray(r), rtol=1e-6)
    np.testing.assert_allclose(cost, expected, rtol=1e-5)
    signal, cost = jax.vmap(expected_fn)(r, info)
    np.testing.assert_allclose(signal, -scale * expected, rtol=1e-5)
    np.testing.assert_allclose(cost, expected, rtol=1e-5)
    # the sampled reward is −c_t, not the expected cost: the two kinds differ
    assert not np.allclose(np.asarray(r), -expected, rtol=1e-2)
    np.testing.assert_allclose(np.asarray(r), -np.asarray(info["cost"]))


def test_expected_reward_is_unbiased_on_average():
    """tr(SV) + tr(M P_t) is what cycle t costs in expectation once the change of the
    cost-to-go is counted (LQG separation, model §1.12):
    E[c_t + x_{t+1}ᵀ S x_{t+1} − x_tᵀ S x_t] = tr(SV) + tr(M P_t), on 4096 reset draws."""
    s = paper_scenario(B_max=50e3)
    B = jnp.full(4, s.B_max / 4)

    @jax.jit
    def one(key):
        k0, k1 = jax.random.split(key)
        state, _ = env.reset(k0, s)
        new, _, r, _, info = env.step_bandwidth(k1, state, B, s)
        lhs = -r + new.x @ s.S @ new.x - state.x @ s.S @ state.x
        return lhs, reward.make_training_reward("expected", 1.0, s)(r, info)[1]

    lhs, expected = jax.vmap(one)(jax.random.split(jax.random.key(1), 4096))
    lhs = np.asarray(lhs, np.float64)
    se = lhs.std(ddof=1) / np.sqrt(lhs.size)
    assert abs(lhs.mean() - float(np.mean(expected))) < 4 * se


def test_unknown_kind():
    with pytest.raises(ValueError, match="sampled.*expected"):
        reward.make_training_reward("dense", 1.0, paper_scenario())
    assert reward.REWARDS == ("sampled", "expected")


# --------------------------------------------------------------------------- conditional cost


@pytest.fixture(scope="module")
def short_episodes():
    """Per-episode sampled costs, conditional costs (`reward.conditional_cost`, as the
    evaluation computes them) and the same without the end term, of greedy over 10-cycle
    episodes at 40 kHz: short enough that the end term matters."""
    from sc3jax.evaluation import episode_metrics
    from sc3jax.schemes.greedy import greedy

    s = paper_scenario(B_max=40e3, horizon=10)
    metrics = jax.jit(lambda k: episode_metrics(s, greedy, k, 2048))(jax.random.key(3))
    without_end = reward.cost_floor(s) + metrics["expected_cost"]
    return tuple(np.asarray(a, np.float64)
                 for a in (metrics["cost"], metrics["conditional_cost"], without_end))  # fmt: skip


def test_conditional_cost_has_the_sampled_costs_expectation(short_episodes):
    """model §7: E[conditional cost] = E[mean_t c_t] on 2048 episodes, where leaving out the
    end term (tr(S P1) − E[x_{N+1}ᵀ S x_{N+1} | info]) / N would show as a bias; and its
    per-episode spread is a fraction of the sampled cost's."""
    sampled, conditional, without_end = short_episodes
    assert np.all(np.isfinite(conditional))
    diff = sampled - conditional
    se = diff.std(ddof=1) / np.sqrt(diff.size)
    assert abs(diff.mean()) < 4 * se, (diff.mean(), se)
    biased = sampled - without_end
    assert abs(biased.mean()) > 8 * biased.std(ddof=1) / np.sqrt(biased.size)
    assert conditional.std() < 0.5 * sampled.std()


def test_conditional_cost_of_a_constant_posterior():
    """With every tr(M P_t) = m and the end state's prior equal to the start's (x̂ = 0,
    P = P1), the conditional cost is tr(S V) + m exactly; an end prior of x̂ with P = P1
    lowers it by x̂ᵀ S x̂ / N (float64 reference)."""
    s = paper_scenario()
    state, _ = env.reset(jax.random.key(0), s)
    costs = jnp.full(8, 0.25)
    floor = np.trace(np.asarray(s.S, np.float64) @ np.asarray(s.V, np.float64))
    np.testing.assert_allclose(reward.conditional_cost(state, costs, s), floor + 0.25, rtol=1e-5)
    xhat = jnp.arange(1.0, 5.0)
    moved = state.replace(xhat=xhat)
    x = np.asarray(xhat, np.float64)
    end = x @ np.asarray(s.S, np.float64) @ x / 8
    np.testing.assert_allclose(reward.conditional_cost(moved, costs, s), floor + 0.25 - end,
                               rtol=1e-5)  # fmt: skip
