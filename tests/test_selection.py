"""Keeping the better of several trained candidates on validation episodes
(evaluation.selection, `sc3jax train --select`): the primary stays unless another beats
it (paired 95% CI below 0), a challenger with non-finite or more diverged episodes is
never kept, and the CLI's choice is the one an independent re-evaluation of the saved
candidates makes."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from sc3jax import agents
from sc3jax.cli import _candidate_configs, _fresh_run_dir, build_parser, main
from sc3jax.evaluation import EvalResult, evaluate
from sc3jax.evaluation.evaluate import paired_difference
from sc3jax.evaluation.selection import select_candidate, validate_candidates
from sc3jax.loop.scenario import paper_scenario


def _result(name: str, costs, diverged: float = 0.0, conditional=None) -> EvalResult:
    """An evaluation with these per-episode costs (the fields selection reads); its
    conditional costs are `conditional`, by default the same numbers."""
    costs = np.asarray(costs, np.float32)
    conditional = costs if conditional is None else np.asarray(conditional, np.float32)
    finite = costs[np.isfinite(costs)]
    return EvalResult(scheme=name, cost_mean=float(finite.mean()),
                      cost_ci95=float(1.96 * finite.std(ddof=1) / np.sqrt(finite.size)),
                      state_cost=0.0, input_cost=0.0, throughput=0.0, bandwidth_share=[1.0],
                      diverged=diverged, nonfinite=float(1 - finite.size / costs.size),
                      expected_cost=0.0, conditional_cost=float(np.mean(conditional)),
                      episodes=costs.size, episode_cost=costs,
                      episode_conditional_cost=conditional)  # fmt: skip


@pytest.fixture(scope="module")
def episodes():
    """Per-episode costs of a primary: widely spread, as LQR costs are (common draws)."""
    return np.random.default_rng(0).gamma(2.0, 0.5, size=400) + 0.5


def _shifted(episodes, shift: float, noise: float, seed: int):
    """The primary's episodes moved by `shift`, plus independent per-episode noise."""
    return episodes + shift + noise * np.random.default_rng(seed).standard_normal(episodes.size)


def test_a_challenger_that_beats_the_primary_is_kept(episodes):
    validation = {"primary": [_result("p", episodes)],
                  "better": [_result("b", _shifted(episodes, -0.05, 0.05, 1))]}  # fmt: skip
    selection = select_candidate(validation)
    assert selection.chosen == "better" and selection.primary == "primary"
    diff = selection.versus_primary["better"]
    assert diff.verdict == "beats" and diff.diff_mean + diff.diff_ci95 < 0
    assert selection.to_dict()["candidates"]["better"]["vs_primary"] == "beats"


def test_a_lower_mean_within_the_noise_keeps_the_primary(episodes):
    """A tie stays with the primary even where the challenger's mean is lower."""
    lower = _shifted(episodes, -0.002, 0.2, 2)
    validation = {"primary": [_result("p", episodes)], "lower": [_result("l", lower)]}
    selection = select_candidate(validation)
    assert selection.validation["lower"].cost_mean < selection.validation["primary"].cost_mean
    assert selection.versus_primary["lower"].verdict == "ties"
    assert selection.chosen == "primary"


def test_the_rule_pairs_the_conditional_cost(episodes):
    """A challenger whose conditional costs lead clearly while its sampled costs carry the
    state noise (a tie there): kept on the default metric, not on the sampled cost; the
    record names the metric and gives both differences."""
    rng = np.random.default_rng(9)
    conditional = 0.3 * episodes  # the part the allocation drives, little spread
    lead = conditional - 0.01 + 0.002 * rng.standard_normal(episodes.size)
    noise = rng.standard_normal((2, episodes.size))  # each agent's own state noise
    primary = _result("p", conditional + noise[0], conditional=conditional)
    challenger = _result("c", lead + noise[1], conditional=lead)
    validation = {"primary": [primary], "challenger": [challenger]}
    selection = select_candidate(validation)
    assert selection.metric == "conditional_cost" and selection.chosen == "challenger"
    assert select_candidate(validation, metric="cost").chosen == "primary"
    entry = selection.to_dict()["candidates"]["challenger"]
    assert entry["vs_primary"] == "beats" and entry["vs_primary_cost"] == "ties"
    assert selection.to_dict()["metric"] == "conditional_cost"
    assert "conditional cost against primary" in selection.summary_line()
    with pytest.raises(ValueError, match="metric must be one of"):
        select_candidate(validation, metric="mean")


def test_of_several_winners_the_lowest_is_kept(episodes):
    validation = {"primary": [_result("p", episodes)],
                  "good": [_result("g", _shifted(episodes, -0.03, 0.02, 3))],
                  "best": [_result("b", _shifted(episodes, -0.06, 0.02, 4))],
                  "worse": [_result("w", _shifted(episodes, +0.05, 0.02, 5))]}  # fmt: skip
    selection = select_candidate(validation)
    assert selection.chosen == "best"
    assert selection.versus_primary["worse"].verdict == "trails"


def test_seeds_are_pooled_per_episode(episodes):
    """Two seeds that each tie the primary but lead on average over the same episodes: the
    pooled difference is the mean of theirs, with a narrower CI (the seeds' noise halves)."""
    seeds = [_result("s0", _shifted(episodes, -0.01, 0.1, 6)),
             _result("s1", _shifted(episodes, -0.01, 0.1, 7))]  # fmt: skip
    selection = select_candidate({"primary": [_result("p", episodes)], "seeds": seeds})
    single = [paired_difference(s, _result("p", episodes)) for s in seeds]
    pooled_diff = selection.versus_primary["seeds"]
    np.testing.assert_allclose(pooled_diff.diff_mean, np.mean([d.diff_mean for d in single]),
                               rtol=1e-5)  # fmt: skip
    assert pooled_diff.diff_ci95 < min(d.diff_ci95 for d in single)
    assert selection.validation["seeds"].episodes == 2 * episodes.size


def test_a_challenger_with_nonfinite_or_more_diverged_episodes_is_never_kept(episodes):
    better = _shifted(episodes, -0.05, 0.05, 8)
    with_nan = better.copy()
    with_nan[3] = np.nan
    for challenger, why in ((_result("n", with_nan), "nonfinite"),
                            (_result("d", better, diverged=0.01), "diverged")):  # fmt: skip
        selection = select_candidate({"primary": [_result("p", episodes)], why: [challenger]})
        assert selection.chosen == "primary" and why not in selection.eligible, why
        assert selection.to_dict()["candidates"][why]["eligible"] is False
    # conditional costs not recorded (NaN): never judged on them, still on the sampled cost
    unrecorded = _result("u", better, conditional=np.full(better.size, np.nan))
    validation = {"primary": [_result("p", episodes)], "unrecorded": [unrecorded]}
    assert select_candidate(validation).chosen == "primary"
    assert select_candidate(validation, metric="cost").chosen == "unrecorded"


def test_bad_candidate_sets_are_refused(episodes):
    with pytest.raises(ValueError, match="no candidates"):
        select_candidate({})
    short = _result("s", episodes[:200])
    with pytest.raises(ValueError, match="same number of validation episodes"):
        select_candidate({"primary": [_result("p", episodes)], "short": [short]})
    with pytest.raises(ValueError, match="same number of validation episodes"):
        select_candidate({"primary": [_result("p", episodes)], "none": []})
    alone = select_candidate({"primary": [_result("p", episodes)]})
    assert alone.chosen == "primary" and alone.versus_primary == {}


def test_validation_of_registered_schemes_matches_direct_paired_evaluations():
    """On real evaluations: sensing beats equal at 60 kHz, so it is kept whichever is the
    primary, and the recorded difference is the one two direct evaluations give."""
    scenario = paper_scenario(B_max=60e3)
    key = jax.random.PRNGKey(11)
    schemes = {"equal": ["equal"], "sensing": ["sensing"]}
    validation = validate_candidates(scenario, schemes, key, 200)
    selection = select_candidate(validation)
    assert selection.chosen == "sensing"
    sensing, equal = (evaluate(scenario, name, key, 200) for name in ("sensing", "equal"))
    direct = paired_difference(sensing, equal, "conditional_cost")
    np.testing.assert_allclose(selection.versus_primary["sensing"].diff_mean, direct.diff_mean,
                               rtol=1e-6)  # fmt: skip
    entry = selection.to_dict()["candidates"]["sensing"]
    np.testing.assert_allclose(entry["vs_primary_cost_mean"],
                               paired_difference(sensing, equal).diff_mean, rtol=1e-6)  # fmt: skip
    flipped = select_candidate({"sensing": validation["sensing"], "equal": validation["equal"]})
    assert flipped.chosen == "sensing" and flipped.versus_primary["equal"].verdict == "trails"


# --------------------------------------------------------------------------- the CLI


def test_default_candidates_follow_the_number_of_sensors(tmp_path):
    """APG trains best alone below MANY_SENSORS and, from there on, mpc_residual_floor
    with best as its challenger; a named --preset trains that one; run.json writes the
    candidates out so that --resume trains the same ones."""
    parser = build_parser()
    few, many = paper_scenario(), paper_scenario(system="k10")
    apg = agents.get_agent("apg")
    assert apg.default_candidates_for(few) == ("best",)
    assert apg.default_candidates_for(many) == ("mpc_residual_floor", "best")
    for spec in agents.AGENTS.values():
        for scenario in (few, many, None):
            candidates = spec.default_candidates_for(scenario)
            assert candidates[0] == spec.default_preset_for(scenario)
            assert set(candidates) <= set(spec.presets) | {""}
    args = parser.parse_args(["train"])
    assert list(_candidate_configs(args, few)) == ["best"] and args.select is None
    argv = ["train", "--total-steps", "4096", "--out", str(tmp_path / "k10")]
    args = parser.parse_args(argv)
    configs = _candidate_configs(args, many)
    assert list(configs) == ["mpc_residual_floor", "best"] and args.preset is None
    assert all(c.total_steps == 4096 for c in configs.values())  # a flag applies to each
    assert configs["best"] == agents.make_config("apg", "best", total_steps=4096)
    args.argv = argv
    saved = json.loads((_fresh_run_dir(args) / "run.json").read_text())["argv"]
    assert saved[-5:] == ["--algo", "apg", "--select", "mpc_residual_floor", "best"]
    named = parser.parse_args(["train", "--preset", "best"])
    assert list(_candidate_configs(named, many)) == ["best"] and named.preset == "best"


def test_train_select_keeps_what_a_fresh_evaluation_of_the_candidates_keeps(tmp_path, capsys):
    from sc3jax.agents import checkpoint

    out = tmp_path / "run"
    # PPO's two presets compile faster than APG's; the selection is the same for any agent
    argv = ["train", "--algo", "ppo", "--select", "paper", "tuned", "--total-steps", "256",
            "--num-envs", "8", "--num-steps", "16", "--minibatch-size", "32", "--seeds", "2",
            "--episodes", "8", "--validation-episodes", "16", "--baselines", "equal",
            "--eval-episodes", "0", "--quiet", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert "selection on validation episodes: kept" in capsys.readouterr().out
    record = json.loads((out / "selection.json").read_text())
    assert record["validation_seed"] == 1 and record["validation_episodes"] == 16
    evaluation = json.loads((out / "evaluation.json").read_text())["config"]
    assert evaluation["preset"] == record["chosen"] and evaluation["selection"]["chosen"]
    # the candidates saved, re-evaluated on the validation key: the same choice
    presets = ("paper", "tuned")
    loaded = {p: checkpoint.load(out / "candidates" / p / "checkpoint") for p in presets}
    schemes = {p: agents.seed_schemes(state, config) for p, (state, config, _) in loaded.items()}
    scenario = loaded["paper"][2]
    again = select_candidate(validate_candidates(scenario, schemes, jax.random.PRNGKey(1), 16))
    assert again.chosen == record["chosen"]
    recorded = record["candidates"]["tuned"]["vs_primary_mean"]
    np.testing.assert_allclose(again.versus_primary["tuned"].diff_mean, recorded, rtol=1e-5)
    # DIR/checkpoint holds the kept candidate
    state, config, _ = checkpoint.load(out / "checkpoint")
    kept_state, kept_config, _ = loaded[record["chosen"]]
    assert config == kept_config
    leaves = [jax.tree.leaves(checkpoint.with_raw_key(s)) for s in (state, kept_state)]
    for leaf, kept in zip(*leaves, strict=True):
        np.testing.assert_array_equal(np.asarray(leaf), np.asarray(kept))
    # resumed when finished: nothing trains again, the same choice and results
    assert main(["train", "--resume", str(out), "--quiet"]) == 0
    assert json.loads((out / "selection.json").read_text())["chosen"] == record["chosen"]
    resumed = json.loads((out / "evaluation.json").read_text())
    assert resumed["config"]["preset"] == record["chosen"]


def test_the_committed_selection_runs_follow_the_rule():
    """The selection runs the README reports (docs/results/selection_k*.json; K = 5-7, 10):
    their candidates are the default's (mpc_residual_floor first, then best, the progress
    line aside), and every recorded choice is the rule applied to the recorded numbers."""
    from pathlib import Path

    from sc3jax.evaluation.evaluate import paired_verdict

    results = Path(__file__).parents[1] / "docs" / "results"
    runs = sorted(results.glob("selection_k*_*.json"))
    assert {path.name.split("_")[1] for path in runs} >= {"k5", "k6", "k7", "k10"}
    for path in runs:
        payload = json.loads(path.read_text())
        for variant, preset in zip(payload["variants"], ("mpc_residual_floor", "best"),
                                   strict=True):  # fmt: skip
            expected = dataclasses.asdict(agents.make_config("apg", preset))
            recorded = {**variant["config"], "progress_every": expected["progress_every"]}
            assert recorded == expected, (path.name, preset)
        selection = payload["selection"]
        for choice in (selection["pooled"], *selection["per_seed"]):
            primary, candidates = choice["primary"], choice["candidates"]
            winners = []
            for name, entry in candidates.items():
                if name == primary:
                    continue
                verdict = paired_verdict(entry["vs_primary_mean"], entry["vs_primary_ci95"])
                assert verdict == entry["vs_primary"], path.name
                if verdict == "beats" and entry["eligible"]:
                    winners.append(name)
            mean = "conditional_cost" if choice.get("metric") == "conditional_cost" else "cost_mean"
            kept = min(winners, key=lambda n: candidates[n][mean]) if winners else primary
            assert choice["chosen"] == kept, path.name
