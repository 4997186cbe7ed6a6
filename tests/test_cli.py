"""The command line (sc3jax.cli): evaluate writes reproducible results, list options and
grid axes take commas and/or spaces, agent flags are checked against --algo's config. Bad
input, by class: tests/test_bad_inputs.py."""

import dataclasses
import json
import os
import subprocess
import sys

import pytest

from sc3jax import agents, schemes
from sc3jax.cli import (
    _agent_config,
    _fresh_run_dir,
    _list,
    _parse_grid,
    _resumed_args,
    _scheme_list,
    build_parser,
    main,
)
from sc3jax.evaluation import RESULT_KEYS
from sc3jax.loop.scenario import paper_scenario


def test_cli_writes_results_with_config_and_scenario(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(["evaluate", "--b-max", "40000", "--schemes", "equal", "sensing",
               "--episodes", "64", "--seed", "1", "--out", str(out)])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "equal" in text and "sensing" in text and "diverged" in text
    data = json.loads(out.read_text())
    assert data["config"]["seed"] == 1 and data["config"]["episodes"] == 64
    assert data["scenario"]["B_max"] == 40000.0
    assert set(data["results"]) == {"equal", "sensing"}
    for res in data["results"].values():
        assert set(RESULT_KEYS) <= set(res)
    assert data["config"]["paired_metric"] == "cost"
    # --paired-metric conditional_cost pairs the conditional costs (model §7)
    cond = tmp_path / "c.json"
    assert main(["evaluate", "--b-max", "40000", "--schemes", "equal", "sensing",
                 "--episodes", "64", "--seed", "1", "--paired-vs", "equal",
                 "--paired-metric", "conditional_cost", "--out", str(cond)]) == 0  # fmt: skip
    assert "conditional cost, paired 95% CI" in capsys.readouterr().out
    entry = json.loads(cond.read_text())["results"]["sensing"]
    equal = json.loads(cond.read_text())["results"]["equal"]
    assert entry["paired_metric"] == "conditional_cost"
    assert entry["paired_vs"] == "equal" and entry["diff_mean"] < 0
    assert entry["conditional_cost"] - equal["conditional_cost"] == pytest.approx(
        entry["diff_mean"], rel=1e-4
    )
    # The written scenario reproduces the same numbers.
    scn_file = tmp_path / "s.json"
    scn_file.write_text(json.dumps(data["scenario"]))
    rc = main(["evaluate", "--scenario", str(scn_file), "--schemes", "equal",
               "--episodes", "64", "--seed", "1", "--out", str(tmp_path / "r2.json")])  # fmt: skip
    again = json.loads((tmp_path / "r2.json").read_text())["results"]["equal"]
    assert again == data["results"]["equal"]


# --------------------------------------------------------------------------- list options


@pytest.mark.parametrize(
    "tokens",
    [["equal,greedy", "full"], ["equal", "greedy,full"], ["equal", "greedy", "full"],
     ["equal,greedy,full"], ["equal, greedy,", ",full"]],
)  # fmt: skip
def test_list_options_take_commas_and_spaces(tokens):
    assert _list(tokens) == ["equal", "greedy", "full"]
    args = build_parser().parse_args(["evaluate", "--schemes", *tokens])
    assert _list(args.schemes) == ["equal", "greedy", "full"]


@pytest.mark.parametrize(
    "tokens",
    [["equal,mpc:H=3,S=8,greedy"], ["equal", "mpc:H=3,S=8", "greedy"],
     ["equal,mpc:H=3", "S=8", "greedy"]],
)  # fmt: skip
def test_scheme_lists_keep_family_settings_together(tokens):
    assert _scheme_list(tokens) == ["equal", "mpc:H=3,S=8", "greedy"]


def test_default_scheme_lists_are_the_registry():
    parser = build_parser()
    assert parser.parse_args(["evaluate"]).schemes == list(schemes.scheme_names())
    assert parser.parse_args(["train"]).baselines == list(schemes.scheme_names())


def _grid(argv):
    args = build_parser().parse_args(["sweep", *argv])
    return _parse_grid([t for group in args.grid for t in group])


def test_grid_values_take_commas_and_spaces():
    want = {"B_max": (20e3, 50e3)}
    assert _parse_grid(["B_max=20e3", "50e3"]) == want
    assert _parse_grid(["B_max=20e3,50e3"]) == want
    assert _grid(["--grid", "B_max=20e3", "50e3"]) == want
    assert _grid(["--grid", "B_max=20e3,50e3"]) == want
    two = {"B_max": (20e3, 50e3), "system": ("paper", "phi2")}
    assert _grid(["--grid", "B_max=20e3", "50e3", "--grid", "system=paper,phi2"]) == two
    assert _grid(["--grid", "B_max=20e3,", "50e3", "system=paper", "phi2"]) == two
    for bad in (["20e3"], ["=1"], ["B_max="]):
        with pytest.raises(ValueError, match="--grid"):
            _parse_grid(bad)


# --------------------------------------------------------------------------- agent flags


@pytest.mark.parametrize(
    ("algo", "flag", "value"),
    [("sac", "--policy-delay", "3"), ("td3", "--ent-coef", "0.1"), ("ppo", "--tau", "0.01"),
     ("sac", "--normalize-obs", None)],
)  # fmt: skip
def test_flag_of_another_agent_exits_2_naming_it(tmp_path, capsys, algo, flag, value):
    argv = ["train", "--algo", algo, flag, *([value] if value else []), "--out", str(tmp_path)]
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0], captured.err
    assert not (tmp_path / "checkpoint").exists()


def test_bad_field_value_and_preset_exit_2(tmp_path, capsys):
    assert main(["train", "--algo", "td3", "--policy-delay", "0", "--out", str(tmp_path)]) == 2
    assert "TD3Config.policy_delay" in capsys.readouterr().err
    assert main(["train", "--algo", "sac", "--preset", "paper", "--out", str(tmp_path)]) == 2
    assert "preset" in capsys.readouterr().err


def test_agent_flags_build_the_config():
    parser = build_parser()
    args = parser.parse_args(["train", "--algo", "td3", "--policy-delay", "3",
                              "--learning-rate", "5e-4", "--preset", "tuned"])  # fmt: skip
    config = _agent_config(args)
    assert type(config).__name__ == "TD3Config"
    assert (config.policy_delay, config.learning_rate, config.reward) == (3, 5e-4, "expected")
    default = _agent_config(parser.parse_args(["train"]))  # apg, preset best
    assert default == agents.make_config("apg", "best") != agents.APGConfig()
    # the preset measured best for the scenario: the network below MANY_SENSORS, the
    # correction of mpc from there on; a named preset or agent wins
    few, many = paper_scenario(), paper_scenario(system="k10")
    assert few.num_sensors < agents.apg.MANY_SENSORS <= many.num_sensors
    assert _agent_config(parser.parse_args(["train"]), few) == default
    residual = _agent_config(parser.parse_args(["train"]), many)
    assert residual == agents.make_config("apg", "mpc_residual_floor")
    assert (residual.network, residual.prior, residual.prior_key) == ("tokens", "mpc", "scheme")
    assert residual.prior_floor == 1e-7
    named = _agent_config(parser.parse_args(["train", "--preset", "best"]), many)
    assert named == default
    ppo_many = _agent_config(parser.parse_args(["train", "--algo", "ppo"]), many)
    assert ppo_many == agents.make_config("ppo", "tuned")
    assert default.total_steps > agents.APGConfig().total_steps
    shorter = _agent_config(parser.parse_args(["train", "--total-steps", "4096"]))
    assert shorter == dataclasses.replace(default, total_steps=4096)  # a flag beats the preset
    args = parser.parse_args(["train", "--preset", "tuned", "--no-normalize-obs",
                              "--ent-coef", "0.01"])  # fmt: skip
    config = _agent_config(args)  # only a preset named: the first agent that has it, ppo
    assert type(config).__name__ == "PPOConfig" and config.reward == "expected"
    assert config.normalize_obs is False and config.ent_coef == 0.01
    args = parser.parse_args(["train", "--algo", "sac", "--ent-coef", "0.2"])
    assert _agent_config(args).ent_coef == 0.2
    args = parser.parse_args(["train", "--algo", "sac", "--target-entropy", "-2"])
    assert _agent_config(args).target_entropy == -2.0  # a str-or-number field, as a number
    args = parser.parse_args(["train", "--algo", "sac", "--target-entropy", "auto"])
    assert _agent_config(args).target_entropy == "auto"


def test_sac_ent_coef_auto_flag():
    """A flag shared by agents whose fields differ in type (--ent-coef: PPO's float, SAC's
    "auto") takes a number or a word; the chosen agent's config checks it."""
    args = build_parser().parse_args(["train", "--algo", "sac", "--ent-coef", "auto"])
    assert _agent_config(args).ent_coef == "auto"
    args = build_parser().parse_args(["train", "--algo", "sac", "--ent-coef", "0.2"])
    assert _agent_config(args).ent_coef == 0.2
    args = build_parser().parse_args(["train", "--algo", "ppo", "--ent-coef", "0.01"])
    assert _agent_config(args).ent_coef == 0.01
    args = build_parser().parse_args(["train", "--algo", "ppo", "--ent-coef", "auto"])
    with pytest.raises(ValueError, match="ent_coef"):
        _agent_config(args)


# --------------------------------------------------------------------------- compile cache


def test_compile_cache_flag_environment_and_default(tmp_path, monkeypatch):
    """--compile-cache wins, then $SC3JAX_COMPILE_CACHE, then JAX's own variable (left to
    JAX), then the XDG cache directory; 'none' turns it off."""
    from sc3jax import cli

    chosen = []
    monkeypatch.setattr(cli, "configure_compile_cache", chosen.append)
    monkeypatch.setenv("SC3JAX_COMPILE_CACHE", str(tmp_path / "env"))
    cli._compile_cache(str(tmp_path / "flag"))
    cli._compile_cache(None)
    cli._compile_cache("none")
    monkeypatch.delenv("SC3JAX_COMPILE_CACHE")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    cli._compile_cache(None)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    cli._compile_cache(None)
    assert chosen == [str(tmp_path / "flag"), str(tmp_path / "env"),
                      str(tmp_path / "xdg" / "sc3jax" / "jax")]  # fmt: skip


def test_compile_cache_that_is_a_file_is_refused_in_one_line(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("")
    argv = ["evaluate", "--schemes", "equal", "--episodes", "2", "--compile-cache", str(target)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("sc3jax: error: --compile-cache:") and err.count("\n") == 1


@pytest.mark.slow  # two train runs in fresh processes
def test_compile_cache_serves_a_second_run_with_the_same_results(tmp_path):
    """The first run fills the cache; the second, served from it, prints the same table."""
    cache = tmp_path / "cache"
    argv = [sys.executable, "-m", "sc3jax", "train", "--algo", "ppo", "--total-steps", "256",
            "--num-steps", "128", "--minibatch-size", "64", "--epochs", "1", "--episodes",
            "4", "--baselines", "equal", "--eval-episodes", "0", "--no-tensorboard",
            "--quiet", "--compile-cache", str(cache)]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "SC3JAX_COMPILE_CACHE"}
    tables = []
    for run in ("one", "two"):
        done = subprocess.run([*argv, "--out", str(tmp_path / run)], env=env,
                              capture_output=True, text=True, check=True)  # fmt: skip
        tables.append(done.stdout.split("\n", 1)[1])  # less the training time line
        if run == "one":
            assert any(cache.iterdir()), "the first run cached nothing"
    assert tables[0] == tables[1].replace(str(tmp_path / "two"), str(tmp_path / "one"))


# --------------------------------------------------------------------------- train


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo", "td3"])
def test_train_writes_checkpoint_metrics_and_evaluation(tmp_path, capsys, algo):
    """`sc3jax train` end to end on a tiny budget: two seeds, a checkpoint that loads, the
    metrics CSV, the learning curve and evaluation.json naming the agent and its config."""
    from sc3jax.agents import checkpoint

    budget = {"ppo": ["--total-steps", "64", "--num-steps", "32", "--minibatch-size", "32",
                      "--epochs", "1"],
              "td3": ["--total-steps", "100", "--log-every", "50", "--batch-size", "16",
                      "--learning-starts", "20"]}[algo]  # fmt: skip
    out = tmp_path / algo
    argv = ["train", "--algo", algo, *budget, "--seeds", "2", "--episodes", "4",
            "--baselines", "equal", "--b-max", "40000", "--quiet", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert "drl_seed1" in capsys.readouterr().out
    for name in ("metrics.csv", "learning_curve.png", "evaluation.json"):
        assert (out / name).is_file(), name
    data = json.loads((out / "evaluation.json").read_text())
    assert data["config"]["agent"] == algo and data["config"]["preset"] == "tuned"
    assert data["config"]["agent_config"]["reward"] == "expected"
    assert set(data["results"]) == {"drl", "drl_seed0", "drl_seed1", "equal"}
    state, config, scenario = checkpoint.load(out / "checkpoint")
    assert type(config).__name__ == f"{algo.upper()}Config" and float(scenario.B_max) == 40e3
    # header + 2 seeds x 2 records (PPO: 64 / 32 updates; TD3: 100 / 50 logging cycles)
    assert len((out / "metrics.csv").read_text().splitlines()) == 1 + 2 * 2
    # the same directory again: refused, then replaced with --overwrite (no stray temporaries)
    assert main(argv) == 2 and "--overwrite" in capsys.readouterr().err
    assert main([*argv, "--overwrite", "--eval-seed", "1"]) == 0
    assert json.loads((out / "evaluation.json").read_text())["config"]["eval_seed"] == 1
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]


def test_run_file_names_the_agent_so_resume_survives_a_change_of_defaults(tmp_path):
    """A new run's run.json spells out --algo and --preset (here the defaults: apg,
    best); a run.json of a run that named neither resumes as the old default, PPO tuned."""
    argv = ["train", "--out", str(tmp_path / "new")]
    args = build_parser().parse_args(argv)
    args.argv = argv
    _agent_config(args, paper_scenario())
    saved = json.loads((_fresh_run_dir(args) / "run.json").read_text())["argv"]
    assert saved[-4:] == ["--algo", "apg", "--preset", "best"]
    old = tmp_path / "old"
    old.mkdir()
    legacy = ["train", "--total-steps", "256", "--num-steps", "128", "--out", str(old)]
    (old / "run.json").write_text(json.dumps({"argv": legacy}))
    args = build_parser().parse_args(["train", "--resume", str(old)])
    args.argv = ["train", "--resume", str(old)]
    resumed = _resumed_args(args)
    assert (resumed.algo, resumed.preset) == ("ppo", "tuned")
