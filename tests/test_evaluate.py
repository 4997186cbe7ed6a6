"""Evaluator and CLI: common random numbers, divergence reporting, output format."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax import allocation
from sc3jax.cli import main
from sc3jax.evaluate import RESULT_KEYS, evaluate, pooled
from sc3jax.scenario import paper_scenario

EPISODES = 200


@pytest.fixture(scope="module")
def scenario():
    return paper_scenario(B_max=50e3)


def test_same_key_is_bit_identical(scenario):
    key = jax.random.PRNGKey(7)
    a = evaluate(scenario, "sensing", key, episodes=EPISODES)
    b = evaluate(scenario, "sensing", key, episodes=EPISODES)
    np.testing.assert_array_equal(a.episode_cost, b.episode_cost)
    assert a.to_dict() == b.to_dict()
    c = evaluate(scenario, "sensing", jax.random.PRNGKey(8), episodes=EPISODES)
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


def test_full_is_a_lower_reference(scenario):
    key = jax.random.PRNGKey(0)
    ref = evaluate(scenario, "full", key, episodes=EPISODES)
    for name in allocation.SCHEMES:
        r = evaluate(scenario, name, key, episodes=EPISODES)
        assert ref.cost_mean <= r.cost_mean + r.cost_ci95 + ref.cost_ci95, name
        assert np.isclose(r.state_cost + r.input_cost, r.cost_mean, rtol=1e-4)


def test_divergence_is_reported_not_nan():
    scn = paper_scenario(B_max=10e3)
    r = evaluate(scn, "equal", jax.random.PRNGKey(0), episodes=EPISODES)
    assert r.diverged > 0.9
    assert np.isfinite(r.cost_mean) and np.isfinite(r.cost_ci95)
    # A long horizon overflows float32: the overflowed episodes are counted, not averaged.
    long = paper_scenario(B_max=10e3, horizon=400)
    r = evaluate(long, "equal", jax.random.PRNGKey(0), episodes=50)
    assert r.nonfinite > 0 and r.diverged == 1.0
    assert np.isnan(r.cost_mean) or np.isfinite(r.cost_mean)


def test_pooled_equals_one_big_evaluation(scenario):
    a = evaluate(scenario, "equal", jax.random.PRNGKey(1), episodes=100)
    b = evaluate(scenario, "equal", jax.random.PRNGKey(2), episodes=100)
    p = pooled("both", [a, b])
    assert p.episodes == 200
    np.testing.assert_allclose(p.cost_mean, np.mean(np.r_[a.episode_cost, b.episode_cost]))
    np.testing.assert_allclose(p.state_cost, (a.state_cost + b.state_cost) / 2, rtol=1e-6)


def test_bad_input_is_rejected(scenario):
    with pytest.raises(ValueError, match="episodes"):
        evaluate(scenario, "equal", jax.random.PRNGKey(0), episodes=0)
    with pytest.raises(ValueError, match="known schemes"):
        evaluate(scenario, "nonexistent", jax.random.PRNGKey(0))


def test_cli_writes_results_with_config_and_scenario(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(["evaluate", "--b-max", "40000", "--schemes", "equal", "sensing",
               "--episodes", "50", "--seed", "1", "--out", str(out)])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "equal" in text and "sensing" in text and "diverged" in text
    data = json.loads(out.read_text())
    assert data["config"]["seed"] == 1 and data["config"]["episodes"] == 50
    assert data["scenario"]["B_max"] == 40000.0
    assert set(data["results"]) == {"equal", "sensing"}
    for res in data["results"].values():
        assert set(RESULT_KEYS) <= set(res)
    # The written scenario reproduces the same numbers.
    scn_file = tmp_path / "s.json"
    scn_file.write_text(json.dumps(data["scenario"]))
    rc = main(["evaluate", "--scenario", str(scn_file), "--schemes", "equal",
               "--episodes", "50", "--seed", "1", "--out", str(tmp_path / "r2.json")])  # fmt: skip
    again = json.loads((tmp_path / "r2.json").read_text())["results"]["equal"]
    assert again == data["results"]["equal"]


@pytest.mark.parametrize(
    "argv, field",
    [
        (["--b-max", "-5"], "B_max"),
        (["--schemes", "equal", "bogus"], "bogus"),
    ],
)
def test_cli_errors_name_the_field(argv, field, capsys):
    assert main(["evaluate", "--episodes", "10", *argv]) == 2
    assert field in capsys.readouterr().err


def test_cli_malformed_scenario_file(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["evaluate", "--scenario", str(bad)]) == 2
    assert "JSON" in capsys.readouterr().err
