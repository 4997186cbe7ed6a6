"""Paired comparisons on common random numbers (evaluation.paired_difference, model §7)."""

import jax
import numpy as np
import pytest

from sc3jax import paper_scenario
from sc3jax.evaluation import evaluate, pooled
from sc3jax.evaluation.evaluate import paired_difference


@pytest.fixture(scope="module")
def results():
    scenario = paper_scenario(B_max=60e3)
    key = jax.random.PRNGKey(11)
    return {name: evaluate(scenario, name, key, episodes=200)
            for name in ("equal", "sensing")}  # fmt: skip


def test_identical_schemes_differ_by_exactly_zero(results):
    d = paired_difference(results["equal"], results["equal"])
    assert d.diff_mean == 0.0 and d.diff_ci95 == 0.0 and d.verdict == "ties"
    assert d.episodes == 200


def test_paired_ci_is_narrower_than_unpaired_and_matches_numpy(results):
    eq, se = results["equal"], results["sensing"]
    d = paired_difference(eq, se)
    diff = eq.episode_cost.astype(np.float64) - se.episode_cost.astype(np.float64)
    np.testing.assert_allclose(d.diff_mean, diff.mean(), rtol=1e-12)
    np.testing.assert_allclose(d.diff_ci95, 1.96 * diff.std(ddof=1) / np.sqrt(diff.size))
    unpaired = 1.96 * np.sqrt(eq.episode_cost.var(ddof=1) / 200 + se.episode_cost.var(ddof=1) / 200)
    assert d.diff_ci95 < 0.7 * unpaired  # common random numbers: strongly correlated costs
    assert d.verdict == "trails"  # equal is far worse than sensing at 60 kHz
    assert paired_difference(se, eq).verdict == "beats"


def test_pooled_result_is_averaged_per_episode(results):
    eq, se = results["equal"], results["sensing"]
    both = pooled("both", [eq, se])  # two "seeds" evaluated on the same key
    d = paired_difference(both, se)
    expected = 0.5 * (eq.episode_cost + se.episode_cost) - se.episode_cost
    np.testing.assert_allclose(d.diff_mean, expected.astype(np.float64).mean(), rtol=1e-6)


@pytest.mark.slow  # compiles evaluations of other lengths
def test_misaligned_episodes_are_refused(results):
    scenario = paper_scenario(B_max=60e3)
    short = evaluate(scenario, "equal", jax.random.PRNGKey(11), episodes=150)
    with pytest.raises(ValueError, match="not a multiple"):
        paired_difference(short, results["equal"])


def test_conditional_cost_pairs_tighter_on_the_same_difference(results):
    """The conditional cost's paired difference (model §7) estimates the sampled one's
    expectation: the two CIs overlap, and the conditional one is several times narrower."""
    eq, se = results["equal"], results["sensing"]
    sampled = paired_difference(se, eq)
    conditional = paired_difference(se, eq, "conditional_cost")
    assert conditional.metric == "conditional_cost" and sampled.metric == "cost"
    gap = abs(conditional.diff_mean - sampled.diff_mean)
    assert gap < sampled.diff_ci95 + conditional.diff_ci95
    assert conditional.diff_ci95 < 0.5 * sampled.diff_ci95
    diff = se.episode_conditional_cost.astype(np.float64) - eq.episode_conditional_cost
    np.testing.assert_allclose(conditional.diff_mean, diff.mean(), rtol=1e-6)
    with pytest.raises(ValueError, match="metric: must be one of"):
        paired_difference(se, eq, "state_cost")


def test_records_keep_the_conditional_costs(results):
    """to_record / from_record round-trip both per-episode arrays; a record written
    before conditional costs were kept reads back with NaN for them (never paired)."""
    from sc3jax.evaluation import EvalResult

    record = results["sensing"].to_record()
    again = EvalResult.from_record(record)
    np.testing.assert_array_equal(again.episode_conditional_cost,
                                  results["sensing"].episode_conditional_cost)  # fmt: skip
    assert again.conditional_cost == results["sensing"].conditional_cost
    old = {k: v for k, v in record.items() if "conditional" not in k}
    legacy = EvalResult.from_record(old)
    assert np.all(np.isnan(legacy.episode_conditional_cost)) and np.isnan(legacy.conditional_cost)
    assert paired_difference(legacy, results["equal"], "conditional_cost").episodes == 0
    np.testing.assert_array_equal(legacy.episode_cost, results["sensing"].episode_cost)
    with pytest.raises(ValueError, match="conditional costs for 200 episodes"):
        EvalResult.from_record({**record, "episode_conditional_cost": [1.0]})
