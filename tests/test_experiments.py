"""Figure scripts (experiments/*.py): each runs in quick mode, in process, and writes a CSV
with the expected columns and no NaN metric, a PNG and a JSON.

All scripts share one output root, so state_input_cost and throughput read the
cost_vs_bmax sweep, and one process, so the quick-mode compilations (same PPO config,
episodes and chunk shapes everywhere) are reused from script to script.
"""

from __future__ import annotations

import csv
import importlib
import json
import math

import pytest

from experiments import common

SCRIPTS = ("cost_vs_bmax", "state_input_cost", "throughput", "cost_vs_T", "cost_vs_power",
           "cost_vs_noise", "allocation_vs_gain", "allocation_vs_phi", "k10",
           "convergence")  # fmt: skip
#: Grid axis of each sweep script's CSV (convergence has its own columns).
AXES = {"cost_vs_bmax": ["B_max"], "state_input_cost": ["B_max"], "throughput": ["B_max"],
        "cost_vs_T": ["T"], "cost_vs_power": ["p_dbw"], "cost_vs_noise": ["sigma_w2"],
        "allocation_vs_gain": ["system", "g0"], "allocation_vs_phi": ["Phi00"],
        "k10": ["B_max"]}  # fmt: skip


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("figures")


@pytest.fixture(scope="module")
def runs(root):
    """Run every script once (in SCRIPTS order: cost_vs_bmax before its readers)."""
    return {}


def _run(runs: dict, root, name: str) -> dict:
    if name not in runs:
        module = importlib.import_module(f"experiments.{name}")
        runs[name] = module.main(["--quick", "--quiet", "--out", str(root / name)])
    return runs[name]


def _read_csv(path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _check_files(root, name: str) -> list[dict]:
    for ext in ("csv", "png", "json"):
        assert (root / name / f"{name}.{ext}").stat().st_size > 0, ext
    payload = json.loads((root / name / f"{name}.json").read_text())
    assert payload["config"]["quick"] is True
    assert "Phi" in payload["scenario"] and "B_max" in payload["scenario"]
    return _read_csv(root / name / f"{name}.csv")


@pytest.mark.parametrize("name", [s for s in SCRIPTS if s != "convergence"])
def test_sweep_script(runs, root, name):
    result = _run(runs, root, name)
    rows = _check_files(root, name)
    assert len(rows) == len(result["rows"])
    columns = set(rows[0])
    module = importlib.import_module(f"experiments.{name}")
    spec = getattr(module, "SPEC", None) or module.FIGURE.spec
    K = spec.base_scenario().num_sensors
    expected = {*AXES[name], "scheme", "seeds", *common.METRICS,
                *(f"share_{k}" for k in range(K))}  # fmt: skip
    assert expected <= columns, expected - columns
    schemes = {r["scheme"] for r in rows}
    assert set(spec.schemes) <= schemes
    points = {tuple(r[a] for a in AXES[name]) for r in rows}
    assert 1 < len(points) <= 4  # quick grids: at most 2 values per axis
    for r in rows:
        for m in (*common.METRICS, *(f"share_{k}" for k in range(K))):
            assert not math.isnan(float(r[m])), (m, r)
        shares = sum(float(r[f"share_{k}"]) for k in range(K))
        if r["scheme"] != "full":
            assert shares <= 1 + 1e-4
    if name.startswith("allocation"):
        assert all(r["share_0_ci95"] != "" for r in rows if r["scheme"] == "drl")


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


def test_convergence(runs, root):
    result = _run(runs, root, "convergence")
    rows = _check_files(root, "convergence")
    b = common.budget(quick=True)
    assert len(rows) == b["total_steps"] // b["num_steps"]
    assert [int(r["env_steps"]) for r in rows] == [
        b["num_steps"] * (u + 1) for u in range(len(rows))
    ]
    for r in rows:
        for m in ("cost", "episode_return"):
            assert math.isfinite(float(r[f"{m}_mean"])) and float(r[f"{m}_ci95"]) >= 0
    assert {"drl", "equal", "sensing", "communication", "greedy"} <= set(result["final"])


def test_parse_args_takes_argv():
    args = common.parse_args("x", ["--quick", "--out", "somewhere", "--seed", "3"])
    assert args.quick and args.out == "somewhere" and args.seed == 3


def test_t_ci95():
    assert common.t_ci95([1.0]) == 0.0
    assert common.t_ci95([1.0, 3.0]) == pytest.approx(12.706 * math.sqrt(2) / math.sqrt(2))
