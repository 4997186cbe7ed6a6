"""Bad input at the command line, by class: every case exits with status 2 and one line on
stderr that names the flag, field or file (the expected text), before anything compiles
or runs: no traceback, no silent acceptance, no output written.

Classes (the id prefix of each case): `path` (output paths: data loss), `file` (scenario
and grid files), `type` (scenario-file values: types and float32 precision), `value`
(flag values and request sizes), `scheme` (scheme names and settings), `agent` (agent
flags), `grid` (sweep axes). The library's own refusals are tested beside the code they
guard (tests/test_scenario.py, test_checkpoint.py, test_sweep.py, test_gym.py,
test_registry.py); `python -m tests.test_bad_inputs` prints the table class -> cases.
"""

from __future__ import annotations

import collections
import json
from collections.abc import Callable
from pathlib import Path

import pytest

from sc3jax.cli import main
from sc3jax.loop.scenario import paper_scenario

Argv = Callable[[Path], list[str]]
TINY = ["--algo", "ppo", "--total-steps", "256", "--num-steps", "128", "--minibatch-size", "64"]


def _file(name: str, content: str | bytes) -> Callable[[Path], str]:
    """A factory of a file `name` with `content` under the test's directory."""

    def make(tmp: Path) -> str:
        path = tmp / name
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        return str(path)

    return make


def _scenario_with(**fields) -> Callable[[Path], str]:
    """A scenario file: the paper default with `fields` replaced (raw JSON values)."""
    data = {**paper_scenario().to_dict(), **fields}
    return _file("scenario.json", json.dumps(data))


def _evaluate_scenario(**fields) -> Argv:
    return lambda tmp: ["evaluate", "--episodes", "4", "--scenario", _scenario_with(**fields)(tmp)]


def _evaluate_file(content: str | bytes) -> Argv:
    """`evaluate` on a scenario file holding `content` exactly."""
    return lambda tmp: ["evaluate", "--scenario", _file("s.json", content)(tmp)]


def _a_file(tmp: Path) -> Path:
    (tmp / "a_file").write_text("x")
    return tmp / "a_file"


def _a_run(tmp: Path) -> Path:
    run = tmp / "run"
    run.mkdir(exist_ok=True)
    (run / "metrics.csv").write_text("an earlier run\n")
    return run


def _evaluate(*flags: str) -> Argv:
    return lambda tmp: ["evaluate", "--episodes", "4", *flags]


def _train(*flags: str) -> Argv:
    return lambda tmp: ["train", *TINY, "--out", str(tmp / "t"), *flags]


def _apg(*flags: str) -> Argv:
    return lambda tmp: ["train", "--algo", "apg", "--total-steps", "1024", "--out",
                        str(tmp / "t"), *flags]  # fmt: skip


def _sweep(*flags: str) -> Argv:
    return lambda tmp: ["sweep", "--episodes", "4", "--out", str(tmp / "s"), *flags]


def _grid_file(text: str | bytes) -> Argv:
    return lambda tmp: _sweep("--grid-file", _file("grid.toml", text)(tmp))(tmp)


PI = str(2**70)
NEG = str(-(2**64))
CASES: list[tuple[str, str, Argv, str]] = [
    # ---- path: a run is never silently replaced, a bad output is found before the work
    (
        "path",
        "train-into-a-run",
        lambda t: ["train", *TINY, "--out", str(_a_run(t))],
        "--overwrite",
    ),
    (
        "path",
        "train-out-is-a-file",
        lambda t: ["train", *TINY, "--out", str(_a_file(t))],
        "is a file, not a directory",
    ),
    (
        "path",
        "train-out-under-a-file",
        lambda t: ["train", *TINY, "--out", str(_a_file(t) / "sub")],
        "cannot create the directory",
    ),
    (
        "path",
        "train-overwrite-a-file",
        lambda t: ["train", *TINY, "--overwrite", "--out", str(_a_file(t))],
        "is a file",
    ),
    (
        "path",
        "evaluate-out-exists",
        lambda t: ["evaluate", "--out", str(_a_file(t))],
        "exists; pass --overwrite",
    ),
    ("path", "evaluate-out-is-a-dir", lambda t: ["evaluate", "--out", str(t)], "is a directory"),
    (
        "path",
        "evaluate-overwrite-a-dir",
        lambda t: ["evaluate", "--overwrite", "--out", str(t)],
        "is a directory",
    ),
    (
        "path",
        "evaluate-out-under-a-file",
        lambda t: ["evaluate", "--out", str(_a_file(t) / "r.json")],
        "a_file is a file",
    ),
    (
        "path",
        "sweep-out-is-a-file",
        lambda t: ["sweep", "--grid", "B_max=2e4", "--out", str(_a_file(t))],
        "is a file",
    ),
    (
        "path",
        "sweep-out-under-a-file",
        lambda t: ["sweep", "--grid", "B_max=2e4", "--out", str(_a_file(t) / "s")],
        "cannot create the directory",
    ),
    # ---- file: unreadable or malformed scenario and grid files, named
    (
        "file",
        "scenario-missing",
        lambda t: ["evaluate", "--scenario", str(t / "no.json")],
        "cannot read",
    ),
    ("file", "scenario-is-a-dir", lambda t: ["evaluate", "--scenario", str(t)], "cannot read"),
    (
        "file",
        "scenario-not-utf8",
        _evaluate_file(b'{"B_max": "\xe9"}'),
        "not UTF-8",
    ),
    (
        "file",
        "scenario-a-list",
        _evaluate_file("[1, 2]"),
        "expected a JSON object",
    ),
    (
        "file",
        "scenario-a-number",
        _evaluate_file("42"),
        "expected a JSON object",
    ),
    (
        "file",
        "scenario-truncated",
        _evaluate_file('{"B_max": 5'),
        "not valid JSON",
    ),
    (
        "file",
        "scenario-empty",
        _evaluate_file(""),
        "not valid JSON",
    ),
    (
        "file",
        "scenario-trailing-comma",
        _evaluate_file('{"B_max": 5e4,}'),
        "not valid JSON",
    ),
    ("file", "scenario-nan-token", _evaluate_scenario(B_max=float("nan")), "B_max"),
    ("file", "scenario-unknown-key", _evaluate_scenario(bogus=1.0), "bogus"),
    (
        "file",
        "scenario-missing-keys",
        _evaluate_file('{"B_max": 5e4}'),
        "missing",
    ),
    (
        "file",
        "scenario-and-num-sensors",
        lambda t: ["evaluate", "--num-sensors", "8", "--scenario", _scenario_with()(t)],
        "--num-sensors/--num-states",
    ),
    (
        "file",
        "sweep-scenario-and-num-states",
        lambda t: _sweep(
            "--grid", "B_max=2e4", "--num-states", "8", "--scenario", _scenario_with()(t)
        )(t),
        "--num-sensors/--num-states",
    ),
    (
        "file",
        "grid-file-missing",
        lambda t: _sweep("--grid-file", str(t / "no.toml"))(t),
        "grid file",
    ),
    ("file", "grid-file-not-toml", _grid_file("axes = [1,"), "not valid TOML"),
    ("file", "grid-file-not-utf8", _grid_file(b"[axes]\nB_max = [\xe9]"), "not UTF-8"),
    ("file", "grid-file-no-axes", _grid_file("schemes = ['equal']"), "needs an [axes] table"),
    ("file", "grid-file-unknown-axis", _grid_file("[axes]\nbogus = [1]"), "unknown axis"),
    (
        "file",
        "grid-file-text-value",
        _grid_file('[axes]\nB_max = ["abc"]'),
        "values must be numbers",
    ),
    ("file", "grid-file-empty-axis", _grid_file("[axes]\nB_max = []"), "at least one value"),
    (
        "file",
        "grid-file-bool-value",
        _grid_file("[axes]\nB_max = [true]"),
        "values must be numbers",
    ),
    # ---- type: scenario-file values, strict types, checked in float32
    ("type", "bool-number", _evaluate_scenario(B_max=True), "B_max"),
    ("type", "string-number", _evaluate_scenario(B_max="50000"), "B_max"),
    ("type", "null-number", _evaluate_scenario(B_max=None), "B_max"),
    ("type", "string-in-array", _evaluate_scenario(g=[1e-12, "1e-12", 1e-12, 1e-12]), "g"),
    ("type", "null-in-array", _evaluate_scenario(g=[1e-12, None, 1e-12, 1e-12]), "g"),
    ("type", "underflow-B_max", _evaluate_scenario(B_max=1e-300), "not representable"),
    ("type", "underflow-N0", _evaluate_scenario(N0=1e-60), "N0"),
    ("type", "overflow-cost-threshold", _evaluate_scenario(cost_threshold=1e39), "cost_threshold"),
    (
        "type",
        "overflow-in-Phi",
        _evaluate_scenario(Phi=[[1e39, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        "Phi",
    ),
    ("type", "underflow-in-g", _evaluate_scenario(g=[1e-12, 1e-12, 1e-50, 1e-12]), "g"),
    ("type", "horizon-huge", _evaluate_scenario(horizon=10**12), "horizon"),
    ("type", "horizon-fraction", _evaluate_scenario(horizon=2.5), "horizon"),
    ("type", "horizon-string", _evaluate_scenario(horizon="40"), "horizon"),
    ("type", "horizon-zero", _evaluate_scenario(horizon=0), "horizon"),
    ("type", "unstable-steps-zero", _evaluate_scenario(unstable_steps=0), "unstable_steps"),
    ("type", "signal-variance-number", _evaluate_scenario(signal_variance=3), "signal_variance"),
    (
        "type",
        "signal-variance-unknown",
        _evaluate_scenario(signal_variance="raw"),
        "signal_variance",
    ),
    ("type", "eps-above-one", _evaluate_scenario(eps=1.5), "eps"),
    ("type", "rho-zero", _evaluate_scenario(rho=0.0), "rho"),
    ("type", "negative-power", _evaluate_scenario(p=[0.1, -0.1, 0.1, 0.1]), "p"),
    ("type", "zero-T", _evaluate_scenario(T=0.0), "T"),
    ("type", "g-wrong-length", _evaluate_scenario(g=[1e-12] * 3), "g"),
    ("type", "Phi-not-square", _evaluate_scenario(Phi=[[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]), "Phi"),
    (
        "type",
        "V-not-psd",
        _evaluate_scenario(V=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, -0.5]]),
        "V",
    ),
    (
        "type",
        "P1-asymmetric",
        _evaluate_scenario(P1=[[1, 2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        "P1",
    ),
    ("type", "C-wrong-columns", _evaluate_scenario(C=[[1.0, 0.0, 0.0]] * 4), "C"),
    (
        "type",
        "negative-sensing-noise",
        _evaluate_scenario(sigma_w2=[0.1, -1.0, 0.1, 0.1]),
        "sigma_w2",
    ),
    ("type", "not-stabilisable", _evaluate_scenario(Gamma=[[0.0] * 4] * 4), "stabilisable"),
    ("type", "Q-not-pd", _evaluate_scenario(Q=[[0.0] * 4] * 4), "Q"),
    ("type", "nested-ragged", _evaluate_scenario(Phi=[[1.0, 2.0], [3.0]]), "Phi"),
    # ---- value: flag values, seeds and request sizes
    ("value", "episodes-not-int", _evaluate("--episodes", "abc"), "--episodes: invalid int"),
    ("value", "episodes-zero", _evaluate("--episodes", "0"), "episodes"),
    ("value", "episodes-negative", _evaluate("--episodes", "-5"), "episodes"),
    (
        "value",
        "evaluate-episodes-too-large",
        _evaluate("--episodes", str(10**12)),
        "GiB, more than this machine's",
    ),
    ("value", "train-episodes-too-large", _train("--episodes", str(10**12)), "GiB"),
    (
        "value",
        "sweep-episodes-too-large",
        lambda t: [
            "sweep",
            "--grid",
            "B_max=2e4",
            "--episodes",
            str(10**12),
            "--out",
            str(t / "s"),
        ],
        "episodes x 40 cycles need about",
    ),  # fmt: skip
    ("value", "seed-beyond-64-bits", _evaluate("--seed", PI), "--seed: must be an integer"),
    ("value", "seed-below-64-bits", _evaluate("--seed", NEG), "--seed: must be an integer"),
    ("value", "eval-seed-below-64-bits", _train("--eval-seed", NEG), "--eval-seed"),
    ("value", "scenario-seed-negative", _evaluate("--scenario-seed", "-1"), "--scenario-seed"),
    ("value", "scenario-seed-beyond-64-bits", _evaluate("--scenario-seed", PI), "--scenario-seed"),
    ("value", "b-max-negative", _evaluate("--b-max", "-5"), "B_max"),
    ("value", "b-max-zero", _evaluate("--b-max", "0"), "B_max"),
    ("value", "b-max-nan", _evaluate("--b-max", "nan"), "B_max: must be finite"),
    ("value", "b-max-inf", _evaluate("--b-max", "inf"), "B_max: must be finite"),
    ("value", "b-max-underflow", _evaluate("--b-max", "1e-300"), "not representable in float32"),
    ("value", "b-max-overflow", _evaluate("--b-max", "1e39"), "not representable in float32"),
    ("value", "b-max-text", _evaluate("--b-max", "fast"), "--b-max: invalid float"),
    ("value", "system-unknown", _evaluate("--system", "bogus"), "--system: invalid choice"),
    ("value", "num-sensors-zero", _evaluate("--num-sensors", "0"), "num_sensors"),
    ("value", "num-sensors-negative", _evaluate("--num-sensors", "-3"), "num_sensors"),
    ("value", "num-sensors-too-many", _evaluate("--num-sensors", "1001"), "num_sensors"),
    ("value", "num-sensors-fraction", _evaluate("--num-sensors", "2.5"), "--num-sensors"),
    ("value", "num-states-fixed-system", _evaluate("--num-states", "5"), "num_states"),
    ("value", "num-states-zero", _evaluate("--system", "k10", "--num-states", "0"), "num_states"),
    (
        "value",
        "chunk-size-zero",
        lambda t: _sweep("--grid", "B_max=2e4", "--chunk-size", "0")(t),
        "--chunk-size: must be an integer >= 1",
    ),
    (
        "value",
        "chunk-size-negative",
        lambda t: _sweep("--grid", "B_max=2e4", "--chunk-size", "-3")(t),
        "--chunk-size",
    ),
    (
        "value",
        "checkpoint-every-negative",
        _train("--checkpoint-every", "-1"),
        "--checkpoint-every",
    ),
    ("value", "eval-episodes-negative", _train("--eval-episodes", "-2"), "--eval-episodes"),
    ("path", "resume-not-a-run", lambda t: ["train", "--resume", str(t)], "no run.json"),
    (
        "file",
        "resume-run-file-not-json",
        lambda t: ["train", "--resume", str(Path(_file("run.json", "{")(t)).parent)],
        "run.json is not a train run file",
    ),
    (
        "value",
        "resume-with-other-flags",
        lambda t: ["train", "--resume", str(t), "--seeds", "2"],
        "--resume: takes every setting",
    ),
    (
        "path",
        "evaluate-checkpoint-missing",
        lambda t: ["evaluate", "--episodes", "4", "--checkpoint", str(t / "nope")],
        "missing state.msgpack",
    ),
    (
        "value",
        "grid-agent-axis-without-drl",
        _sweep("--grid", "clip=0.1", "--schemes", "equal"),
        "add drl",
    ),
    (
        "value",
        "grid-learning-rate-negative",
        _sweep("--grid", "learning_rate=-1", "--schemes", "drl"),
        "learning_rate",
    ),
    ("value", "seeds-zero", _train("--seeds", "0"), "--seeds"),
    ("value", "seeds-negative", _train("--seeds", "-1"), "--seeds"),
    ("value", "paired-vs-unknown", _evaluate("--paired-vs", "bogus"), "--paired-vs: 'bogus'"),
    (
        "value",
        "paired-metric-unknown",
        _evaluate("--paired-metric", "mean"),
        "argument --paired-metric: invalid choice: 'mean'",
    ),
    (
        "value",
        "paired-vs-not-evaluated",
        _evaluate("--schemes", "equal", "--paired-vs", "greedy"),
        "--paired-vs: 'greedy' is not among",
    ),
    (
        "value",
        "train-paired-vs-not-evaluated",
        _train("--baselines", "equal", "--paired-vs", "mpc"),
        "--paired-vs: 'mpc'",
    ),
    ("value", "unknown-flag", _evaluate("--bogus", "1"), "unrecognized arguments: --bogus"),
    ("value", "no-command", lambda t: [], "required: command"),
    ("value", "unknown-command", lambda t: ["fly"], "invalid choice: 'fly'"),
    # ---- scheme: names and family settings
    ("scheme", "unknown", _evaluate("--schemes", "bogus"), "bogus"),
    ("scheme", "unknown-in-list", _evaluate("--schemes", "equal,bogus"), "bogus"),
    ("scheme", "mpc-H-zero", _evaluate("--schemes", "mpc:H=0"), "H must be an integer in [1, 40]"),
    ("scheme", "mpc-H-too-large", _evaluate("--schemes", "mpc:H=41"), "H"),
    ("scheme", "mpc-S-zero", _evaluate("--schemes", "mpc:S=0"), "S"),
    ("scheme", "mpc-S-too-large", _evaluate("--schemes", "mpc:S=1000"), "S"),
    ("scheme", "mpc-unknown-setting", _evaluate("--schemes", "mpc:depth=3"), "parameter 'depth=3'"),
    ("scheme", "mpc-H-text", _evaluate("--schemes", "mpc:H=abc"), "H"),
    ("scheme", "mpc-H-fraction", _evaluate("--schemes", "mpc:H=2.5"), "H"),
    ("scheme", "prescient-iters-negative", _evaluate("--schemes", "prescient:iters=-1"), "iters"),
    (
        "scheme",
        "prescient-descents-zero",
        _evaluate("--schemes", "prescient:descents=0"),
        "descents",
    ),
    ("scheme", "prescient-mpc-two", _evaluate("--schemes", "prescient:mpc=2"), "mpc"),
    ("scheme", "settings-on-a-plain-scheme", _evaluate("--schemes", "equal:H=3"), "equal"),
    (
        "scheme",
        "prescient-needs-innovation",
        lambda t: (
            _evaluate_scenario(signal_variance="second_moment")(t) + ["--schemes", "prescient"]
        ),
        "signal_variance='innovation'",
    ),  # fmt: skip
    ("scheme", "train-baseline-unknown", _train("--baselines", "bogus"), "bogus"),
    (
        "scheme",
        "sweep-scheme-unknown",
        lambda t: _sweep("--grid", "B_max=2e4", "--schemes", "bogus")(t),
        "bogus",
    ),  # fmt: skip
    # ---- agent: every config field checked against --algo's config
    ("agent", "algo-unknown", _train("--algo", "bogus"), "--algo: invalid choice"),
    ("agent", "preset-unknown", _train("--preset", "bogus"), "--preset"),
    ("agent", "gamma-above-one", _train("--gamma", "1.5"), "gamma"),
    ("agent", "gamma-zero", _train("--gamma", "0"), "gamma"),
    ("agent", "gae-lambda-above-one", _train("--gae-lambda", "1.5"), "gae_lambda"),
    ("agent", "hidden-zero", _train("--hidden", "0"), "hidden"),
    ("agent", "total-steps-zero", _train("--total-steps", "0"), "total_steps"),
    ("agent", "learning-rate-nan", _train("--learning-rate", "nan"), "learning_rate"),
    ("agent", "learning-rate-negative", _train("--learning-rate", "-1"), "learning_rate"),
    ("agent", "num-envs-zero", _train("--num-envs", "0"), "num_envs"),
    ("agent", "minibatch-zero", _train("--minibatch-size", "0"), "minibatch_size"),
    ("agent", "epochs-zero", _train("--epochs", "0"), "epochs"),
    ("agent", "clip-negative", _train("--clip", "-1"), "clip"),
    ("agent", "max-grad-norm-zero", _train("--max-grad-norm", "0"), "max_grad_norm"),
    ("agent", "network-unknown", _train("--network", "bogus"), "network"),
    ("agent", "reward-unknown", _train("--reward", "bogus"), "reward"),
    ("agent", "td3-flag-for-ppo", _train("--policy-delay", "2"), "--policy-delay"),
    ("agent", "sac-buffer-zero", _train("--algo", "sac", "--buffer-size", "0"), "buffer_size"),
    ("agent", "td3-tau-above-one", _train("--algo", "td3", "--tau", "2"), "tau"),
    (
        "agent",
        "apg-prior-unknown",
        _apg("--preset", "tokens", "--prior", "bogus"),
        "APGConfig.prior: must be '' or a causal registered scheme",
    ),
    (
        "agent",
        "apg-prior-without-tokens",
        _apg("--prior", "greedy"),
        "APGConfig.prior: needs network 'tokens'",
    ),
    (
        "agent",
        "apg-prior-key-without-prior",
        _apg("--preset", "tokens", "--prior-key", "observation"),
        "APGConfig.prior_key: needs a prior",
    ),
    (
        "agent",
        "apg-prior-key-unknown",
        _apg("--preset", "mpc_residual", "--prior-key", "fresh"),
        "APGConfig.prior_key: must be one of ('fixed', 'observation', 'scheme')",
    ),
    # ---- selection among presets (`train --select`)
    ("agent", "select-twice", _apg("--select", "best", "best"), "--select: name each preset once"),
    (
        "agent",
        "select-and-preset",
        _apg("--select", "best", "tokens", "--preset", "best"),
        "--select: give it or --preset, not both",
    ),
    ("agent", "select-unknown", _apg("--select", "best", "bogus"), "--select: agent 'apg' has"),
    (
        "agent",
        "select-equal-configs",
        _apg("--num-envs", "32", "--select", "default", "best"),
        "give the same config",
    ),
    (
        "value",
        "validation-seed-is-eval-seed",
        _apg("--select", "default", "tokens", "--validation-seed", "0"),
        "--validation-seed: must differ from --eval-seed",
    ),
    (
        "value",
        "validation-episodes-one",
        _apg("--select", "default", "tokens", "--validation-episodes", "1"),
        "--validation-episodes",
    ),
    ("value", "validation-seed-beyond-64-bits", _apg("--validation-seed", PI), "--validation-seed"),
    # ---- grid: sweep axes
    ("grid", "no-equals", _sweep("--grid", "B_max"), "--grid: expected NAME=V1,V2"),
    ("grid", "no-name", _sweep("--grid", "=1"), "--grid: expected NAME=V1,V2"),
    ("grid", "unknown-axis", _sweep("--grid", "bogus=1"), "unknown axis 'bogus'"),
    ("grid", "text-value", _sweep("--grid", "B_max=abc"), "values must be numbers, got 'abc'"),
    ("grid", "empty-axis", _sweep("--grid", "B_max="), "at least one value"),
    ("grid", "unknown-system", _sweep("--grid", "system=bogus"), "unknown system 'bogus'"),
    ("grid", "negative-seed", _sweep("--grid", "scenario_seed=-1"), "integers >= 0"),
    ("grid", "fractional-seed", _sweep("--grid", "scenario_seed=1.5"), "integers >= 0"),
    ("grid", "nan-value", _sweep("--grid", "B_max=nan"), "must be finite"),
    ("grid", "invalid-point", _sweep("--grid", "B_max=2e4,-5"), "B_max"),
    ("grid", "invalid-T", _sweep("--grid", "T=0"), "T"),
    ("grid", "no-axis", _sweep(), "give at least one axis"),
]


@pytest.mark.parametrize(
    "argv, text", [c[2:] for c in CASES], ids=[f"{c[0]}:{c[1]}" for c in CASES]
)
def test_bad_input_exits_2_with_one_line_naming_it(tmp_path, capsys, argv, text):
    args = argv(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert main(args) == 2, args
    captured = capsys.readouterr()
    err = captured.err
    assert text in err, (args, err)
    assert err.count("\n") == 1 and "Traceback" not in err, (args, err)
    assert captured.out == "", (args, captured.out)  # refused before any work
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    new = [p for p in after if p not in before and p.name not in ("t", "s")]
    assert new == [], (args, new)  # nothing written (an output directory may be made)


def test_case_ids_are_unique_and_every_class_is_tried():
    ids = [f"{c[0]}:{c[1]}" for c in CASES]
    assert len(ids) == len(set(ids))
    assert set(c[0] for c in CASES) == {"path", "file", "type", "value", "scheme", "agent", "grid"}
    assert len(CASES) >= 120


def test_a_refused_train_leaves_the_earlier_run_as_it_was(tmp_path):
    run = _a_run(tmp_path)
    assert main(["train", *TINY, "--out", str(run)]) == 2
    assert sorted(p.name for p in run.iterdir()) == ["metrics.csv"]
    assert (run / "metrics.csv").read_text() == "an earlier run\n"


if __name__ == "__main__":
    counts = collections.Counter(c[0] for c in CASES)
    print("| class | cases |\n|---|---|")
    for cls, n in counts.items():
        print(f"| {cls} | {n} |")
    print(f"| all | {sum(counts.values())} |")
