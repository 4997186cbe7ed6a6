"""Experiment scripts (experiments/*.py): quick modes, output files and CSV columns.

The default run keeps only what is cheap: the helpers, a check that importing the
scripts has no side effects, and one representative figure (cost_vs_bmax's quick grid
with one baseline, so nothing trains) with the CSV-column / no-NaN checks. Every
figure script's full quick mode, the sweep reuse, convergence, scheduling, algorithms
and the benchmarks are `slow` (`make test-all`).

The scripts run in this process, in one shared output root (state_input_cost and
throughput read the cost_vs_bmax sweep), so the quick-mode compilations (same PPO
config, episodes and chunk shapes everywhere) are reused from script to script.
"""

from __future__ import annotations

import csv
import importlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from experiments import budgets, figures, setup, sweeps, tables

FIGURES = ("cost_vs_bmax", "state_input_cost", "throughput", "cost_vs_T", "cost_vs_power",
           "cost_vs_noise", "allocation_vs_gain", "allocation_vs_phi", "k10")  # fmt: skip
#: Grid axis of each sweep script's CSV (convergence has its own columns).
AXES = {"cost_vs_bmax": ["B_max"], "state_input_cost": ["B_max"], "throughput": ["B_max"],
        "cost_vs_T": ["T"], "cost_vs_power": ["p_dbw"], "cost_vs_noise": ["sigma_w2"],
        "allocation_vs_gain": ["system", "g0"], "allocation_vs_phi": ["Phi00"],
        "k10": ["B_max"]}  # fmt: skip
#: Every module of experiments/ (importing any of them must not touch JAX or XLA_FLAGS).
MODULES = ("setup", "budgets", "tables", "plotting", "sweeps", "figures", *FIGURES,
           "convergence", "scheduling", "algorithms", "reproduce", "bench_ppo",
           "bench_online", "bench_scale", "ppo_quality", "brax_compare", "tune_ppo",
           "transfer", "profile_floor", "bench_evaluate", "best_learned",
           "apg_ablation", "bench_batch_of_one", "planner_sizing", "prior_floor",
           "bench_xla_cpu", "conditional_cost", "bench_compile_flags")  # fmt: skip


@pytest.fixture(scope="module", autouse=True)
def _keep_environment():
    """The scripts' `main` edits XLA_FLAGS (`setup.configure_cpu`; bench_online also
    JAX_PLATFORMS): start JAX's backend first, with the suite's flags, so this process
    keeps its device count, and restore both variables afterwards (later subprocesses)."""
    jax.devices()
    saved = {k: os.environ.get(k) for k in ("XLA_FLAGS", "JAX_PLATFORMS")}
    yield
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("figures")


@pytest.fixture(scope="module")
def runs():
    """name -> main()'s result, each script run once per module."""
    return {}


def _run(runs: dict, root: Path, name: str, *extra: str) -> dict:
    if name not in runs:
        module = importlib.import_module(f"experiments.{name}")
        runs[name] = module.main(["--quick", "--quiet", "--out", str(root / name), *extra])
    return runs[name]


def _read_csv(path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _check_files(out: Path, name: str) -> list[dict]:
    for ext in ("csv", "png", "json"):
        assert (out / f"{name}.{ext}").stat().st_size > 0, ext
    payload = json.loads((out / f"{name}.json").read_text())
    assert payload["config"]["quick"] is True
    assert "Phi" in payload["scenario"] and "B_max" in payload["scenario"]
    return _read_csv(out / f"{name}.csv")


def _check_sweep_rows(rows: list[dict], axes: list[str], spec: sweeps.SweepSpec) -> None:
    """Columns, schemes, quick-grid size, no NaN metric, shares ≤ 1 (but `full`)."""
    K = spec.base_scenario().num_sensors
    shares = [f"share_{k}" for k in range(K)]
    expected = {*axes, "scheme", "seeds", *sweeps.METRICS, *shares}
    assert expected <= set(rows[0]), expected - set(rows[0])
    assert set(spec.schemes) <= {r["scheme"] for r in rows}
    points = {tuple(r[a] for a in axes) for r in rows}
    assert 1 < len(points) <= 4  # quick grids: at most 2 values per axis
    for r in rows:
        for m in (*sweeps.METRICS, *shares):
            assert not math.isnan(float(r[m])), (m, r)
        if r["scheme"] != "full":
            assert sum(float(r[s]) for s in shares) <= 1 + 1e-4


# --------------------------------------------------------------------------- default run


def test_parse_args_takes_argv():
    args = setup.parse_args("x", ["--quick", "--out", "somewhere", "--seed", "3"], name="x")
    assert args.quick and args.out == "somewhere" and args.seed == 3
    assert setup.parse_args("x", ["--seed", str(-(2**63))], name="x").seed == -(2**63)


def test_apg_ablation_train_seed_defaults_to_the_seed():
    """--train-seed picks other training keys (more seeds for a finished run); without it
    the training keys come from --seed, as before the flag."""
    parse = importlib.import_module("experiments.apg_ablation")._parse
    assert parse(["--quick", "--seed", "4"]).train_seed == 4
    args = parse(["--quick", "--seed", "4", "--train-seed", "1"])
    assert (args.seed, args.train_seed) == (4, 1)


@pytest.mark.parametrize(
    ("script", "argv", "flag"),
    [("apg_ablation", ["--seed", str(2**63)], "--seed"),  # past jax.random.key's int64
     ("apg_ablation", ["--train-seed", "1.5"], "--train-seed"),
     ("planner_sizing", ["--seed", str(-(2**63) - 1)], "--seed"),
     ("best_learned", ["--seeds", "two"], "--seeds"),
     ("cost_vs_bmax", ["--seed", "1e3"], "--seed")],
)  # fmt: skip
def test_scripts_refuse_what_argparse_refuses_in_one_line(capsys, script, argv, flag):
    """A value argparse refuses (a seed outside int64, a non-integer) exits with status 2
    and one line naming the script and the flag, not argparse's usage block."""
    with pytest.raises(SystemExit) as exc:
        importlib.import_module(f"experiments.{script}").main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"{script}: error: argument {flag}: ") and "\n" not in err


def test_figure_budget_takes_the_spec_then_the_flag_episodes():
    spec = sweeps.SweepSpec(axes={"B_max": (1e4,)}, quick={"B_max": (1e4,)}, episodes=300)

    def episodes(*argv: str) -> int:
        args = setup.parse_args("x", list(argv), sweeps.add_spec_args, name="x")
        return sweeps.figure_budget(args, spec)["episodes"]

    assert episodes() == 300
    assert episodes("--quick") == budgets.budget(True)["episodes"]  # quick keeps its budget
    assert episodes("--episodes", "7") == episodes("--quick", "--episodes", "7") == 7
    assert sweeps.figure_budget(setup.parse_args("x", [], name="x"), sweeps.SweepSpec({}, {}))[
        "episodes"] == budgets.budget(False)["episodes"]  # fmt: skip
    with pytest.raises(SystemExit):
        episodes("--episodes", "0")


def test_t_ci95():
    assert tables.t_ci95([1.0]) == 0.0
    assert tables.t_ci95([1.0, 3.0]) == pytest.approx(12.706 * math.sqrt(2) / math.sqrt(2))


def test_imports_have_no_side_effects():
    """Importing every script leaves XLA_FLAGS, JAX's backends and matplotlib alone."""
    code = (
        "import importlib, os, sys\n"
        f"for m in {MODULES!r}: importlib.import_module('experiments.' + m)\n"
        "from jax._src import xla_bridge\n"
        "assert not xla_bridge._backends, 'a JAX backend started at import'\n"
        "assert 'XLA_FLAGS' not in os.environ, os.environ['XLA_FLAGS']\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    repo = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=repo, env=env, timeout=300)


def _quick_cost_vs_bmax(out: Path, *flags: str) -> dict:
    module = importlib.import_module("experiments.cost_vs_bmax")
    return module.main(["--quick", "--quiet", "--out", str(out), *flags])


@pytest.fixture(scope="module")
def quick_equal(tmp_path_factory):
    """cost_vs_bmax's quick grid with `equal` alone: (output directory, main's result)."""
    out = tmp_path_factory.mktemp("quick") / "cost_vs_bmax"
    return out, _quick_cost_vs_bmax(out, "--schemes", "equal")


def test_quick_figure_baselines(quick_equal):
    """cost_vs_bmax's quick grid with one baseline (no training): CSV, PNG, JSON."""
    schemes = ("equal",)
    out, result = quick_equal
    rows = _check_files(out, "cost_vs_bmax")
    assert len(rows) == len(result["rows"]) == 2 * len(schemes)
    spec = sweeps.SweepSpec(axes={}, quick={}, schemes=schemes)
    _check_sweep_rows(rows, ["B_max"], spec)
    config = json.loads((out / "cost_vs_bmax.json").read_text())["config"]
    assert config["schemes"] == list(schemes) and config["ppo"] is None


def test_merge_completes_a_figure_and_checks_the_shared_scheme(quick_equal, tmp_path):
    """--merge: a run of sensing and equal joins the saved equal-only figure (equal agrees:
    the same episodes), in the figure's scheme order, and says so in its JSON."""
    saved, _ = quick_equal
    out = tmp_path / "merged"
    result = _quick_cost_vs_bmax(out, "--schemes", "sensing", "equal",
                                 "--merge", str(saved / "cost_vs_bmax.csv"))  # fmt: skip
    rows = _read_csv(out / "cost_vs_bmax.csv")
    assert [r["scheme"] for r in rows] == [r["scheme"] for r in result["rows"]]
    assert [r["scheme"] for r in rows] == ["equal"] * 2 + ["sensing"] * 2  # the figure's order
    merged = json.loads((out / "cost_vs_bmax.json").read_text())["config"]["merged"]
    assert merged["file"] == "cost_vs_bmax.csv" and merged["schemes"] == []  # equal: this run's
    again = tmp_path / "sensing_only"
    _quick_cost_vs_bmax(again, "--schemes", "sensing", "--merge", str(saved / "cost_vs_bmax.csv"))
    config = json.loads((again / "cost_vs_bmax.json").read_text())["config"]
    assert config["merged"]["schemes"] == ["equal"] and config["schemes"] == ["sensing"]
    assert sorted(r["scheme"] for r in _read_csv(again / "cost_vs_bmax.csv")) == sorted(
        r["scheme"] for r in rows)  # fmt: skip


def test_learned_rows_are_any_of_drl_and_apg():
    """The figure's trainer trains what its schemes name: PPO ("drl") and APG in one
    program (PPO's settings first, so earlier chunks stay valid), APG alone, or nothing."""
    args = setup.parse_args("x", ["--quick"], sweeps.add_spec_args, name="x")

    def runner(*schemes: str):
        return sweeps.learned_rows_runner(args, sweeps.SweepSpec({}, {}, schemes=schemes))

    both, alone = runner("drl", "apg", "greedy"), runner("apg", "greedy")
    assert both.names == ("drl", "apg") and both.settings["also"]["apg"]["agent"] == "apg"
    assert alone.names == ("apg",) and alone.settings["agent"] == "apg"
    assert alone.settings["config"] == both.settings["also"]["apg"]["config"]
    assert runner("drl").names == ("drl",) and runner("equal", "greedy") is None


@pytest.mark.parametrize("quick", [True, False])
def test_apg_row_trains_the_preset_sc3jax_train_picks(quick):
    """A figure's `apg` row is the agent `sc3jax train` would train there: the network
    alone below `apg.MANY_SENSORS` sensors, the mpc correction with its 1e-7 floor at
    K = 10; the sweep's settings (its chunk hash) and its trainer agree on it."""
    from experiments import cost_vs_bmax, k10
    from sc3jax.agents import apg

    args = setup.parse_args("x", ["--quick"] if quick else [], sweeps.add_spec_args, name="x")
    for spec, preset in ((cost_vs_bmax.SPEC, "best"), (k10.SPEC, "mpc_residual_floor")):
        assert apg.measured_best_preset(spec.base_scenario()) == preset
        trained = sweeps.learned_rows_runner(args, spec).settings["also"]["apg"]["config"]
        assert trained == sweeps.settings(args, spec)["apg"]
        fields = {**apg.PRESETS[preset], **({"total_steps": 512, "num_envs": 8} if quick else {})}
        assert {k: trained[k] for k in fields} == fields
        assert trained["prior"] == apg.PRESETS[preset].get("prior", "")


def test_merge_replaces_learned_rows_and_compares_the_others(capsys):
    """A learned row (apg, its seeds) of other training settings replaces the saved one
    without a comparison; a baseline of another cost is refused."""
    from experiments.cost_vs_bmax import FIGURE

    def row(scheme: str, cost: float) -> dict:
        return {"B_max": 5e4, "scheme": scheme, "cost_mean": cost}

    saved = [row("apg", 3.0), row("apg_seed0", 3.0), row("greedy", 3.1), row("mpc", 3.0)]
    merge = figures.Merged("cost_vs_bmax.csv", saved, {})
    run = [row("apg", 2.8), row("apg_seed0", 2.8), row("greedy", 3.1)]
    merge.check_shared(run, FIGURE)  # apg differs: replaced, not compared
    record = merge.record(run)
    assert record["replaced"] == ["apg", "apg_seed0"] and record["schemes"] == ["mpc"]
    order = ["apg_seed0", "apg", "greedy", "mpc"]  # a sweep's: seed rows where drl is
    assert [r["scheme"] for r in merge.rows_with(run, FIGURE.spec.schemes)] == order
    with pytest.raises(SystemExit) as stop:
        merge.check_shared([row("greedy", 3.2)], FIGURE)
    assert stop.value.code == 2 and "greedy at B_max = 50000" in capsys.readouterr().err


def _tampered_copy(saved: Path, tmp_path: Path) -> Path:
    """The saved figure with equal's first cost raised by 1%."""
    text = (saved / "cost_vs_bmax.csv").read_text().splitlines()
    header, first = text[0].split(","), text[1].split(",")
    column = header.index("cost_mean")
    first[column] = repr(float(first[column]) * 1.01)
    (tmp_path / "cost_vs_bmax.csv").write_text("\n".join([text[0], ",".join(first), *text[2:]]))
    (tmp_path / "cost_vs_bmax.json").write_text((saved / "cost_vs_bmax.json").read_text())
    return tmp_path / "cost_vs_bmax.csv"


def test_merge_refuses_other_episodes_other_grids_and_other_costs(quick_equal, tmp_path, capsys):
    """One line naming --merge, exit 2: a file of other settings before anything runs, a
    shared scheme whose costs differ after the run (nothing merged is written)."""
    saved, _ = quick_equal
    csv_file = str(saved / "cost_vs_bmax.csv")
    bad = [(["--episodes", "8", "--merge", csv_file], "has episodes 16, this run 8"),
           (["--values", "20000", "--merge", csv_file], "has grid"),
           (["--merge", str(saved / "cost_vs_bmax.json")], "is not a figure CSV"),
           (["--merge", _tampered_copy(saved, tmp_path)], "not the same episodes")]  # fmt: skip
    for flags, message in bad:
        with pytest.raises(SystemExit) as stop:
            _quick_cost_vs_bmax(tmp_path / "out", "--schemes", "equal", *map(str, flags))
        err = capsys.readouterr().err.strip().splitlines()
        assert stop.value.code == 2 and len(err) == 1, err
        assert err[0].startswith("cost_vs_bmax: --merge: ") and message in err[0], err
    assert not (tmp_path / "out" / "cost_vs_bmax.csv").exists()


# --------------------------------------------------------------------------- slow: quick modes


@pytest.mark.slow
@pytest.mark.parametrize("name", FIGURES)
def test_figure_script(runs, root, name):
    result = _run(runs, root, name)
    rows = _check_files(root / name, name)
    assert len(rows) == len(result["rows"])
    module = importlib.import_module(f"experiments.{name}")
    _check_sweep_rows(rows, AXES[name], module.SPEC)
    if name.startswith("allocation"):
        assert all(r["share_0_ci95"] != "" for r in rows if r["scheme"] == "drl")


@pytest.mark.slow
def test_reuse_of_cost_vs_bmax_sweep(runs, root):
    for name in ("cost_vs_bmax", "state_input_cost", "throughput"):
        _run(runs, root, name)
    own = json.loads((root / "cost_vs_bmax" / "cost_vs_bmax.json").read_text())["config"]
    for name in ("state_input_cost", "throughput"):
        cfg = json.loads((root / name / f"{name}.json").read_text())["config"]
        assert cfg["reused_sweep"] and cfg["sweep_dir"] == own["sweep_dir"]
        assert _read_csv(root / name / f"{name}.csv") == _read_csv(
            root / "cost_vs_bmax" / "cost_vs_bmax.csv"
        )


@pytest.mark.slow
def test_convergence(runs, root):
    result = _run(runs, root, "convergence")
    rows = _check_files(root / "convergence", "convergence")
    b = budgets.budget(quick=True)
    assert len(rows) == b["total_steps"] // b["num_steps"]
    assert [int(r["env_steps"]) for r in rows] == [
        b["num_steps"] * (u + 1) for u in range(len(rows))
    ]
    for r in rows:
        for m in ("cost", "episode_return"):
            assert math.isfinite(float(r[f"{m}_mean"])) and float(r[f"{m}_ci95"]) >= 0
    assert {"drl", "equal", "sensing", "communication", "greedy"} <= set(result["final"])


@pytest.mark.slow
def test_scheduling(runs, root):
    payload = _run(runs, root, "scheduling")
    rows = _read_csv(root / "scheduling" / "scheduling.csv")
    assert {r["scheme"] for r in rows} >= {"drl", "scheduling", "equal"}
    assert len(payload["cost"]) == 2  # the quick grid's two B_max values
    for r in rows:
        for m in sweeps.METRICS:
            assert not math.isnan(float(r[m])), (m, r)
    assert (root / "scheduling" / "scheduling.png").stat().st_size > 0


@pytest.mark.slow
def test_algorithms(runs, root):
    payload = _run(runs, root, "algorithms")
    rows = _read_csv(root / "algorithms" / "algorithms.csv")
    assert {r["algorithm"] for r in rows} == {"ppo", "apg", "apgd", "sac", "td3"}
    evals = [r for r in rows if r["env_steps"] == "eval"]
    assert len(evals) == 5 and all(math.isfinite(float(r["cost"])) for r in evals)
    assert [e["scheme"] for e in payload["evaluation"]] == [
        "equal",
        "ppo_seed0",
        "apg_seed0",
        "apgd_seed0",
        "sac_seed0",
        "td3_seed0",
    ]
    curve = [r for r in rows if r["env_steps"] != "eval"]
    assert all(float(r["wall_seconds"]) > 0 for r in curve)
    # the distilled agent's curve starts after its DAgger steps (each a window of envs)
    config = payload["configs"]["apgd"]
    distilled = [int(r["env_steps"]) for r in curve if r["algorithm"] == "apgd"]
    assert distilled[0] == (config["distill_steps"] + 1) * config["num_envs"] * config["window"]
    assert (root / "algorithms" / "algorithms.png").stat().st_size > 0


@pytest.mark.slow  # two quick trainings
def test_algorithms_subset_is_named_after_it(tmp_path):
    """`--algorithms apg ppo` trains those two, in that order, into algorithms_apg_ppo.*."""
    payload = importlib.import_module("experiments.algorithms").main(
        ["--quick", "--quiet", "--algorithms", "apg", "ppo", "apg", "--out", str(tmp_path)]
    )
    assert payload["figure"] == "algorithms_apg_ppo" and set(payload["configs"]) == {"apg", "ppo"}
    assert [e["scheme"] for e in payload["evaluation"]] == ["equal", "apg_seed0", "ppo_seed0"]
    rows = _read_csv(tmp_path / "algorithms_apg_ppo.csv")
    assert {r["algorithm"] for r in rows} == {"apg", "ppo"}
    assert (tmp_path / "algorithms_apg_ppo.png").stat().st_size > 0


def test_growth_exponent_is_the_log_log_slope_from_k4():
    from experiments.bench_scale import growth_exponent

    sizes = [1, 2, 4, 8, 16]
    assert growth_exponent(sizes, [9.0, 9.0, 1.0, 4.0, 16.0]) == pytest.approx(2.0)
    assert growth_exponent([1, 2, 4], [1.0, 2.0, 3.0]) is None  # one point from K = 4


@pytest.mark.slow
def test_bench_scale_runs(tmp_path):
    payload = importlib.import_module("experiments.bench_scale").main(
        ["--sensors", "1", "4", "8", "--square", "4", "--schemes", "equal", "greedy", "tokens",
         "--envs", "2", "--step-envs", "4", "--repeats", "1", "--ppo-max", "4",
         "--out", str(tmp_path)]
    )  # fmt: skip
    rows = payload["rows"]
    assert {r["series"] for r in rows} == {"equal", "greedy", "tokens", "step@1", "step@4", "ppo"}
    assert {r["sensors"] for r in rows if r["series"] == "ppo"} == {1, 4}
    assert all(r["us_per_env_cycle"] > 0 for r in rows)
    assert all(r["memory_mib"] > 0 for r in rows if r["series"] in ("ppo", "step@4"))
    assert payload["exponents"]["n=4/greedy"] is not None
    assert (tmp_path / "bench_scale.png").stat().st_size > 0


@pytest.mark.slow
def test_profile_floor_runs(tmp_path):
    """The profile's quick mode: a floor below each measured update, FLOPs counted, every
    part of the env step timed, the JSON carrying the versions."""
    importlib.import_module("experiments.profile_floor").main(["--quick", "--out", str(tmp_path)])
    report = json.loads((tmp_path / "profile_floor.json").read_text())
    peak = report["peak_gflops"]["one 1536^3 product"]
    for name, floor in report["floors"].items():
        assert 0 < floor["floor_update_s"] <= floor["measured_update_s"], name
        gradient = report["settings"][name]["gradient"]
        assert gradient["flops"] > 0 and gradient["gflops_per_s"] < 1.5 * peak, name
    assert set(report["env_ns_per_step"]) >= {"random draws", "whole step", "step + auto-reset"}
    assert all(v > 0 for v in report["env_ns_per_step"].values())
    assert report["versions"]["jax"] == jax.__version__


@pytest.mark.slow
def test_benchmarks_run(capsys):
    """bench_online and ppo_quality at tiny sizes (smoke: they run and print)."""
    importlib.import_module("experiments.bench_online").main(["--cycles", "200", "--repeats", "1"])
    importlib.import_module("experiments.ppo_quality").main(
        ["--total-steps", "256", "--num-steps", "256", "--minibatch-size", "128",
         "--episodes", "4"]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert "µs/cycle" in out and "equal: cost" in out and "seed 0: eval cost" in out


@pytest.mark.slow  # four APG programs (the suite's one device: one key per case)
def test_bench_batch_of_one_times_both_programs_and_they_agree(tmp_path, monkeypatch):
    # its main asks for 2 devices in XLA_FLAGS: restored after this test, so that later
    # subprocesses (bench_evaluate's one-device worker) do not inherit the count
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    payload = importlib.import_module("experiments.bench_batch_of_one").main(
        ["--system", "paper", "--b-max", "50", "--out", str(tmp_path), "--variant",
         '{"total_steps": 256, "num_envs": 8, "window": 4, "hidden": 8}']
    )  # fmt: skip
    for case in ("one_per_device", "one_on_one_device"):
        result = payload["results"][case]
        assert result["vmap_s"] > 0 and result["blocks_s"] > 0
        assert result["max_relative_gap"] < 1e-5  # the same training, batched otherwise
    assert json.loads((tmp_path / "bench_batch_of_one.json").read_text())["devices"] >= 1


@pytest.mark.slow  # two interpreters, each compiling APG's distillation
def test_bench_compile_flags_times_both_settings(tmp_path):
    payload = importlib.import_module("experiments.bench_compile_flags").main(
        ["--repeats", "1", "--out", str(tmp_path)]
    )
    settings = payload["settings"]
    split = "--xla_cpu_parallel_codegen_split_count=1"
    assert split in settings["one_part"] and split not in settings["default_parts"]
    assert all(len(v) == 1 and v[0] > 0 for v in payload["seconds"].values())
    written = json.loads((tmp_path / "bench_compile_flags.json").read_text())
    assert written["ratio_one_part"] == pytest.approx(
        payload["seconds"]["one_part"][0] / payload["seconds"]["default_parts"][0]
    )


@pytest.mark.slow  # two interpreters, each compiling a sweep chunk
def test_bench_xla_cpu_runs_both_settings_and_they_agree(tmp_path):
    payload = importlib.import_module("experiments.bench_xla_cpu").main(
        ["--system", "paper", "--points", "40", "50", "--seeds", "1", "--episodes", "4",
         "--out", str(tmp_path), "--variant", '{"total_steps": 256, "num_envs": 8}']
    )  # fmt: skip
    on, off = payload["results"]["ynn_fusions_on"], payload["results"]["ynn_fusions_off"]
    assert "ynn_fusion_type" not in on["xla_flags"] and off["xla_flags"].endswith("type=")
    assert len(on["seconds"]) == len(off["resident_gb"]) == 2
    assert payload["max_relative_gap"] < 1e-4  # the same chunk, fused otherwise
    assert json.loads((tmp_path / "bench_xla_cpu.json").read_text())["speedup"] > 0


def test_planner_sizing_pairs_every_spec_with_the_versus_scheme(tmp_path):
    """At K = 10 against equal (evaluated first, so its own difference is 0): `full` (every
    sensor the whole budget: a reference over the budget) costs less on the same draws, and the
    files carry the system and the reference."""
    payload = importlib.import_module("experiments.planner_sizing").main(
        ["--system", "k10", "--b-max", "75e3", "--versus", "equal", "--specs", "full",
         "equal", "--episodes", "4", "--out", str(tmp_path)]
    )  # fmt: skip
    rows = payload["rows"]
    assert [r["scheme"] for r in rows] == ["equal", "full"]  # the repeat evaluated once
    assert rows[0]["diff_mean"] == 0 and {r["versus"] for r in rows} == {"equal"}
    assert rows[1]["diff_mean"] < 0 and rows[1]["us_per_cycle"] > 0
    saved = json.loads((tmp_path / "planner_sizing.json").read_text())
    assert saved["budget"]["system"] == "k10" and saved["budget"]["versus"] == "equal"


def test_conditional_cost_script_pairs_both_costs(tmp_path):
    """equal and sensing at 60 kHz: the conditional difference agrees with the sampled one
    within their CIs and is the narrower; each scheme's sampled − conditional cost lies
    within three of its CIs of 0 (one expectation); the JSON holds the rows."""
    rows = importlib.import_module("experiments.conditional_cost").main(
        ["--b-max", "60", "--schemes", "equal", "sensing", "--episodes", "128",
         "--out", str(tmp_path)]
    )["rows"]  # fmt: skip
    assert [r["scheme"] for r in rows] == ["equal", "sensing"]
    sensing = rows[1]
    gap = abs(sensing["cost_diff_mean"] - sensing["conditional_cost_diff_mean"])
    assert gap < sensing["cost_diff_ci95"] + sensing["conditional_cost_diff_ci95"]
    assert sensing["sd_ratio"] > 2 and sensing["conditional_cost_verdict"] == "beats"
    for row in rows:
        assert abs(row["sampled_minus_conditional"]) < 3 * row["sampled_minus_conditional_ci95"]
    saved = json.loads((tmp_path / "conditional_cost.json").read_text())
    assert saved["rows"] == rows and saved["budget"]["schemes"] == ["equal", "sensing"]


@pytest.mark.slow  # ~20 s: greedy's episodes compiled with the floored splits
def test_prior_floor_costs_scale_with_the_floor(tmp_path):
    """Along greedy's episodes at 20 kHz (sensors switched off), the floored split costs
    more than greedy's bandwidths, and a floor 1000 times smaller costs ≥ 100 times less."""
    rows = importlib.import_module("experiments.prior_floor").main(
        ["--system", "paper", "--b-max", "20e3", "--prior", "greedy", "--episodes", "2",
         "--floors", "1e-4", "1e-7", "--out", str(tmp_path)]
    )["rows"]  # fmt: skip
    assert [r["floor"] for r in rows] == [1e-4, 1e-7] and rows[0]["switched_off_per_cycle"] > 0
    assert rows[0]["diff_mean"] > 0 and abs(rows[1]["diff_mean"]) < rows[0]["diff_mean"] / 100
    saved = json.loads((tmp_path / "prior_floor.json").read_text())
    assert saved["budget"]["prior"] == "greedy" and saved["rows"] == rows


@pytest.mark.slow  # two interpreters, each compiling an evaluation
def test_bench_evaluate_runs_on_one_device_and_on_two(tmp_path):
    payload = importlib.import_module("experiments.bench_evaluate").main(
        ["--system", "paper", "--scheme", "equal", "--episodes", "5", "--out", str(tmp_path)]
    )  # fmt: skip
    assert [run["devices"] for run in payload["runs"]] == [1, 2]
    assert payload["max_relative_gap"] < 1e-5  # the same episodes (equal has no optimiser)
    assert json.loads((tmp_path / "bench_evaluate.json").read_text())["speedup"] > 0


@pytest.mark.slow
def test_transfer_runs(tmp_path):
    """The token-policy transfer script at tiny sizes: one agent trained at K = 3, the
    references and the transferred agent at K = 3 and 5, paired verdicts written."""
    payload = importlib.import_module("experiments.transfer").main(
        ["--sensors", "3", "5", "--train-at", "--transfer-from", "3", "--episodes", "4",
         "--steps", "1024", "--distill-steps", "1", "--out", str(tmp_path)]
    )  # fmt: skip
    schemes = {(r["num_sensors"], r["scheme"]) for r in payload["rows"]}
    assert schemes == {
        (K, s)
        for K in (3, 5)
        for s in ("equal", "sensing", "communication", "greedy", "transfer_seed0")
    }
    learned = [r for r in payload["rows"] if r["scheme"] == "transfer_seed0"]
    assert all(r["vs_greedy"] in ("beats", "ties", "trails") for r in learned)
    assert (tmp_path / "transfer.csv").stat().st_size > 0


@pytest.mark.slow  # three small APG trainings
def test_apg_ablation_pairs_every_variant_with_the_base_on_common_keys(tmp_path):
    """A variant whose config equals the base's trains the same agents (the same keys):
    paired difference exactly 0; another window trains other agents; the paired mean to
    greedy is the difference of the means (every episode finite, the same episodes)."""
    payload = importlib.import_module("experiments.apg_ablation").main(
        ["--quick", "--variant", "{}", "--variant", '{"max_grad_norm": 1.0}', "--variant",
         '{"window": 4}', "--validation-episodes", "8", "--out", str(tmp_path)]
    )  # fmt: skip
    rows = {(r["variant"], r["seed"]): r for r in payload["rows"]}
    greedy = payload["run"]["budget"]["references"]["greedy"]["cost_mean"]
    for seed in range(2):
        base, same = rows[("best", seed)], rows[("max_grad_norm=1.0", seed)]
        other = rows[("window=4", seed)]
        assert same["cost_mean"] == base["cost_mean"] and same["vs_base_mean"] == 0.0
        assert other["cost_mean"] != base["cost_mean"]
        for row in (base, same, other):
            assert row["vs_greedy_mean"] == pytest.approx(row["cost_mean"] - greedy, abs=1e-5)
    windows = [v["config"]["window"] for v in payload["variants"]]
    assert windows == [16, 16, 4] and payload["variants"][0]["verdict"] == "ties"
    assert (tmp_path / "apg_ablation.csv").stat().st_size > 0
    assert payload["run"]["budget"]["references_read"] is False  # written for a rerun:
    assert len(list((tmp_path / "references").iterdir())) == 1  # one file for the point
    # selection on other episodes (key --seed + 2): the base's twin ties it exactly, so it
    # is never kept; pooled over the seeds and per seed
    selection = payload["selection"]
    assert selection["validation_seed"] == 2 and len(selection["per_seed"]) == 2
    for choice in (selection["pooled"], *selection["per_seed"]):
        twin = choice["candidates"]["max_grad_norm=1.0"]
        assert twin["vs_primary_mean"] == 0.0 and twin["vs_primary"] == "ties"
        assert choice["primary"] == "best" and choice["chosen"] != "max_grad_norm=1.0"


def test_best_learned_k10_budgets_replace_the_groups_axes():
    module = importlib.import_module("experiments.best_learned")
    cases = (([], module.GROUPS["k10"]["axes"]), (["--quick"], {"B_max": (100e3,)}),
             (["--k10-b-max", "75", "120.5"], {"B_max": (75e3, 120.5e3)}))  # fmt: skip
    for argv, expected in cases:
        assert module.group_axes("k10", module._parse(argv)) == expected
    paper = module.group_axes("paper", module._parse(["--k10-b-max", "75"]))
    assert paper == module.GROUPS["paper"]["axes"]  # only the k10 group's budgets


def test_cached_references_are_read_back_and_a_tampered_file_recomputed(tmp_path, monkeypatch):
    module = importlib.import_module("experiments.sweeps")
    import numpy as np

    from sc3jax import evaluation, paper_scenario

    scenario = paper_scenario(B_max=40e3, horizon=20)
    names = ("equal", "sensing")
    first, read = module.cached_references(scenario, names, 5, 4, tmp_path)
    assert not read and list(first) == list(names)
    (path,) = tmp_path.iterdir()
    real = evaluation.evaluate_many
    monkeypatch.setattr(evaluation, "evaluate_many", lambda *a: pytest.fail("evaluated again"))
    again, read = module.cached_references(scenario, names, 5, 4, tmp_path)
    assert read
    for name in names:  # what pairs again: every per-episode cost, in its dtype
        np.testing.assert_array_equal(again[name].episode_cost, first[name].episode_cost)
        assert again[name].episode_cost.dtype == first[name].episode_cost.dtype
        assert again[name].to_dict() == first[name].to_dict()
    monkeypatch.setattr(evaluation, "evaluate_many", real)
    saved = json.loads(path.read_text())
    saved["rows"][0]["episode_cost"][0] += 1.0
    path.write_text(json.dumps(saved))
    with pytest.warns(UserWarning, match="do not match their hash"):
        redone, read = module.cached_references(scenario, names, 5, 4, tmp_path)
    assert not read
    np.testing.assert_array_equal(redone["equal"].episode_cost, first["equal"].episode_cost)
    _, read = module.cached_references(scenario, names, 6, 4, tmp_path)  # another key: its own file
    assert not read and len(list(tmp_path.iterdir())) == 2


@pytest.mark.parametrize(
    "script, argv, flag",
    [("transfer", ["--sensors", "0"], "--sensors"), ("transfer", ["--seeds", "0"], "--seeds"),
     ("transfer", ["--khz-per-sensor", "-1"], "--khz-per-sensor"),
     ("best_learned", ["--k10-episodes", "1"], "--k10-episodes"),
     ("best_learned", ["--k10-b-max", "75", "nan"], "--k10-b-max"),
     ("tune_ppo", ["--batches", "0"], "--batches"),
     ("bench_evaluate", ["--devices", "1"], "--devices"),
     ("best_learned", ["--reference-cache", "pyproject.toml"], "--reference-cache"),
     ("apg_ablation", ["--reference-cache", "pyproject.toml"], "--reference-cache"),
     ("best_learned", ["--steps", "1000", "--num-envs", "64"], "--steps / --num-envs"),
     ("best_learned", ["--num-envs", "0"], "--num-envs"),
     ("best_learned", ["--groups", "k10", "--k10-b-max", "1e40"], "--k10-b-max"),
     ("apg_ablation", ["--variant", "[1]"], "--variant '[1]'"),
     ("apg_ablation", ["--variant", "{window: 8}"], "--variant '{window: 8}'"),
     ("apg_ablation", ["--variant", '{"hiden": 128}'], """--variant '{"hiden": 128}'"""),
     ("apg_ablation", ["--variant", '{"learning_rate": NaN}'],
      """--variant '{"learning_rate": NaN}'"""),
     ("apg_ablation", ["--variant", '{"window": 2, "hidden": 8}', "--variant",
                       '{"hidden": 8, "window": 2}'], "--variant"),
     ("apg_ablation", ["--b-max", "0"], "--b-max"),
     ("apg_ablation", ["--b-max", "1e40"], "--b-max"),  # not a float32
     ("apg_ablation", ["--references", "prescient"], "--references"),
     ("apg_ablation", ["--episodes", "1"], "--episodes"),
     ("apg_ablation", ["--validation-episodes", "1"], "--validation-episodes"),
     ("apg_ablation", ["--num-sensors", "0"], "--num-sensors"),
     ("apg_ablation", ["--system", "paper", "--num-states", "6"], "--num-states"),  # 4 states
     ("bench_batch_of_one", ["--b-max", "-5"], "--b-max"),
     ("planner_sizing", ["--versus", "nope"], "--versus"),
     ("planner_sizing", ["--specs", "mpc:H=99"], "--specs"),
     ("planner_sizing", ["--episodes", "1"], "--episodes"),
     ("planner_sizing", ["--system", "k10", "--b-max", "1e60"], "--b-max"),
     ("conditional_cost", ["--schemes", "equal"], "--schemes"),
     ("conditional_cost", ["--schemes", "equal", "bogus"], "--schemes"),
     ("conditional_cost", ["--episodes", "1"], "--episodes"),
     ("conditional_cost", ["--b-max", "0"], "--b-max"),
     ("prior_floor", ["--prior", "prescient"], "--prior"),
     ("prior_floor", ["--floors", "1e-4", "0"], "--floors"),
     ("prior_floor", ["--floors", "1e-50"], "--floors"),  # 0 in float32
     ("prior_floor", ["--episodes", "1"], "--episodes"),
     ("bench_batch_of_one", ["--variant", '{"hiden": 8}'], """--variant '{"hiden": 8}'"""),
     ("bench_xla_cpu", ["--points", "75", "-5"], "--points"),
     ("bench_xla_cpu", ["--points", "1e40"], "--points"),  # not a float32
     ("bench_xla_cpu", ["--seeds", "0"], "--seeds"),
     ("bench_xla_cpu", ["--calls", "0"], "--calls"),
     ("bench_xla_cpu", ["--variant", '{"hiden": 8}'], """--variant '{"hiden": 8}'"""),
     ("bench_compile_flags", ["--repeats", "0"], "--repeats")],
)  # fmt: skip
def test_scripts_refuse_bad_flags(capsys, script, argv, flag):
    """Bad sizes exit with status 2 and one line naming the flag, before any training."""
    with pytest.raises(SystemExit) as exc:
        importlib.import_module(f"experiments.{script}").main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"{script}: {flag}:") and "\n" not in err
