"""Sweep engine (sc3jax.evaluation.sweep, model §7): grid == single runs, one compilation per
scheme for all chunks, fake multi-device == one device, resume, the drl runner."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from sc3jax import agents, schemes
from sc3jax.evaluation import evaluate
from sc3jax.evaluation.evaluate import _evaluate_jit
from sc3jax.evaluation.sweep import Grid, drl_runner, run_sweep, write_csv

EPISODES = 64
GRID = Grid(axes={"B_max": (40e3, 60e3), "sigma_w2": (0.1, 0.5)})
#: Chunks of 3 grid points (4 points: a full chunk and a padded one); the tests share the
#: compiled chunk evaluation of "equal".
CHUNK = 3


def test_grid_points_and_validation():
    assert len(GRID.points()) == 4
    assert GRID.points()[1] == {"B_max": 40e3, "sigma_w2": 0.5}
    with pytest.raises(ValueError, match="unknown axis"):
        Grid(axes={"bandwidth": (1.0,)})
    with pytest.raises(ValueError, match="B_max"):
        run_sweep(Grid(axes={"B_max": (-1.0,)}), ["equal"], "unused", progress=False)
    with pytest.raises(ValueError, match="known schemes"):
        run_sweep(GRID, ["nope"], "unused", progress=False)


def test_axes_edit_the_right_fields():
    g = Grid(axes={"g0": (1e-12,), "Phi00": (0.7,), "p_dbw": (-20.0,)})
    s = g.scenario(g.points()[0])
    assert float(s.g[0]) == pytest.approx(1e-12) and float(s.Phi[0, 0]) == pytest.approx(0.7)
    np.testing.assert_allclose(s.p, 0.01, rtol=1e-6)
    ref = Grid(axes={"B_max": (50e3,)}).scenario({"B_max": 50e3})
    np.testing.assert_allclose(s.g[1:], ref.g[1:])
    assert not np.allclose(s.G, ref.G)  # LQR re-derived for the edited Φ


def test_grid_equals_single_runs(tmp_path):
    rows = run_sweep(GRID, ["equal"], tmp_path, episodes=EPISODES, chunk_size=CHUNK,
                     progress=False)  # fmt: skip
    assert len(rows) == 4
    key = jax.random.PRNGKey(0)
    for row in rows:
        point = {k: row[k] for k in GRID.axes}
        single = evaluate(GRID.scenario(point), row["scheme"], key, episodes=EPISODES)
        np.testing.assert_allclose(row["cost_mean"], single.cost_mean, rtol=1e-5)
        np.testing.assert_allclose(row["diverged"], single.diverged)
        np.testing.assert_allclose(
            [row[f"share_{k}"] for k in range(4)], single.bandwidth_share, rtol=1e-5
        )


def test_resume_after_interruption(tmp_path):
    kw = dict(episodes=EPISODES, chunk_size=CHUNK, progress=False)
    full = run_sweep(GRID, ["equal"], tmp_path / "a", **kw)
    partial = run_sweep(GRID, ["equal"], tmp_path / "b", stop_after_chunks=1, **kw)
    assert len(partial) == CHUNK
    resumed = run_sweep(GRID, ["equal"], tmp_path / "b", **kw)
    write_csv(full, tmp_path / "a.csv")
    write_csv(resumed, tmp_path / "b.csv")
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()
    # A changed setting does not reuse stale chunks.
    other = run_sweep(GRID, ["equal"], tmp_path / "b", seed=1, **kw)
    assert other != resumed


def test_a_corrupted_chunk_is_recomputed_with_a_warning(tmp_path):
    kw = dict(episodes=EPISODES, chunk_size=CHUNK, progress=False)
    rows = run_sweep(GRID, ["equal"], tmp_path, **kw)
    chunk = tmp_path / "chunks" / "chunk_0000.json"
    saved = json.loads(chunk.read_text())
    assert saved["versions"]["jax"] == jax.__version__ and len(saved["sha256"]) == 64
    edited = {**saved, "rows": [{**saved["rows"][0], "cost_mean": 0.0}, *saved["rows"][1:]]}
    for bad in (json.dumps(edited), "[1, 2]", '{"rows": 3', json.dumps({**saved, "versions": {}})):
        chunk.write_text(bad)
        with pytest.warns(UserWarning, match=r"sweep chunk .*chunk_0000.json: .*recomputing it"):
            again = run_sweep(GRID, ["equal"], tmp_path, **kw)
        assert again == rows  # recomputed, never used
    assert json.loads(chunk.read_text()) == saved


@pytest.mark.slow  # two fresh interpreters, each compiling the sweep and training
def test_four_fake_devices_equal_one(tmp_path):
    """4 points over 4 devices: each device evaluates, trains and evaluates its agent on a
    block of one point (unbatched, `devices.map_blocks`); the rows are one device's.
    greedy is left out: its search's discrete choices flip under float rounding, so its
    costs move by up to 2e-3 between batchings, on one device too."""
    script = textwrap.dedent(f"""
        import json, sys, sc3jax
        sc3jax.configure_cpu(devices=int(sys.argv[1]))
        import jax
        from sc3jax import agents
        from sc3jax.evaluation.sweep import Grid, drl_runner, run_sweep
        grid = Grid(axes={{"B_max": (40e3, 60e3), "sigma_w2": (0.1, 0.5)}})
        config = agents.APGConfig(total_steps=2 * 64, num_envs=8, window=8, hidden=16)
        runner = drl_runner(config, seeds=1, episodes={EPISODES}, train_seed=2)
        rows = run_sweep(grid, ["equal", "sensing", "drl"],
                         {str(tmp_path)!r} + "/d" + str(jax.device_count()),
                         episodes={EPISODES}, chunk_size=4, progress=False, drl=runner)
        print(json.dumps([jax.device_count(), rows]))
    """)
    out = {}
    for n in (1, 4):
        env = {**os.environ, "JAX_PLATFORMS": "cpu"}
        res = subprocess.run([sys.executable, "-c", script, str(n)], env=env,
                             capture_output=True, text=True, check=True)  # fmt: skip
        count, rows = json.loads(res.stdout.strip().splitlines()[-1])
        assert count == n
        out[n] = rows
    assert {r["scheme"] for r in out[4]} == {"equal", "sensing", "drl", "drl_seed0"}
    apart = {}
    for a, b in zip(out[1], out[4], strict=True):
        assert a.keys() == b.keys()
        for k in a:
            if isinstance(a[k], float):
                apart[a["scheme"], k] = abs(a[k] - b[k]) / max(abs(a[k]), 1e-12)
            else:
                assert a[k] == b[k]
    worst = sorted(apart.items(), key=lambda item: -item[1])[:5]
    assert worst[0][1] < 1e-5, worst


def test_sweep_cli_with_toml_grid(tmp_path):
    from sc3jax.cli import main

    grid_file = tmp_path / "grid.toml"
    grid_file.write_text("[axes]\nB_max = [40e3, 60e3]\n")
    out = tmp_path / "out"
    assert main(["sweep", "--grid-file", str(grid_file), "--grid", "sigma_w2=0.1,0.5",
                 "--schemes", "equal", "--episodes", str(EPISODES), "--chunk-size", str(CHUNK),
                 "--out", str(out)]) == 0  # fmt: skip
    text = (out / "results.csv").read_text().splitlines()
    assert text[0].startswith("B_max,sigma_w2,scheme") and len(text) == 5
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["config"]["grid"]["axes"] == {"B_max": [40e3, 60e3], "sigma_w2": [0.1, 0.5]}
    assert main(["sweep", "--grid", "bogus=1", "--out", str(out)]) == 2


@pytest.mark.slow  # trains 4 agents in one program, then 4 single runs
def test_drl_grid_equals_single_train_and_evaluate(tmp_path):
    """2x2 grid with drl == four separate agents.train + evaluate runs (same keys)."""
    from sc3jax.agents import ppo

    config = ppo.PPOConfig(total_steps=512, num_steps=256, minibatch_size=128, epochs=2,
                           **ppo.PRESETS["tuned"])  # fmt: skip
    runner = drl_runner(config, seeds=1, episodes=32, train_seed=5)
    rows = run_sweep(GRID, ["drl"], tmp_path, episodes=32, chunk_size=4, progress=False,
                     drl=runner)  # fmt: skip
    pooled_rows = [r for r in rows if r["scheme"] == "drl"]
    assert len(pooled_rows) == 4
    train_key = jax.random.split(jax.random.key(5), 1)[0]
    for row in pooled_rows:
        scn = GRID.scenario({k: row[k] for k in GRID.axes})
        state, _ = agents.train(train_key, scn, config)
        single = evaluate(scn, agents.as_scheme(state, config), jax.random.PRNGKey(0), episodes=32)
        np.testing.assert_allclose(row["cost_mean"], single.cost_mean, rtol=2e-3)
        np.testing.assert_allclose(
            [row[f"share_{k}"] for k in range(4)], single.bandwidth_share, rtol=2e-3, atol=1e-4
        )


def test_drl_runner_refuses_two_learners_of_one_name():
    config = agents.APGConfig(total_steps=64, num_envs=4, window=8)
    with pytest.raises(ValueError, match="row names must differ"):
        drl_runner(config, also={"drl": config})


@pytest.mark.slow  # trains PPO and APG agents in one program, then APG alone
def test_two_learners_in_one_sweep_are_each_its_own_run(tmp_path):
    """PPO as "drl" and APG as "apg" in one drl hook: each has its pooled and per-seed rows,
    APG's equal a sweep of APG alone on the same keys and draws; the bound plans with both."""
    from sc3jax.agents import ppo

    ppo_config = ppo.PPOConfig(total_steps=256, num_steps=128, minibatch_size=64, epochs=1)
    apg_config = agents.APGConfig(total_steps=2 * 64, num_envs=8, window=8, hidden=16)
    grid = Grid(axes={"B_max": (40e3, 60e3)})
    kw = dict(episodes=8, chunk_size=2, progress=False)
    both = drl_runner(ppo_config, seeds=2, episodes=8, also={"apg": apg_config})
    rows = run_sweep(grid, ["drl", "greedy", "prescient"], tmp_path / "both", drl=both, **kw)
    names = [r["scheme"] for r in rows[:10]]
    assert names == ["drl", "drl", "drl_seed0", "drl_seed0", "drl_seed1", "drl_seed1",
                     "apg", "apg", "apg_seed0", "apg_seed0"]  # fmt: skip
    assert {"greedy", "prescient", "apg_seed1"} <= {r["scheme"] for r in rows}
    alone = drl_runner(apg_config, seeds=2, episodes=8, name="apg")
    single = run_sweep(grid, ["drl"], tmp_path / "alone", drl=alone, **kw)
    for name in ("apg", "apg_seed0", "apg_seed1"):
        got = [r["cost_mean"] for r in rows if r["scheme"] == name]
        want = [r["cost_mean"] for r in single if r["scheme"] == name]
        np.testing.assert_allclose(got, want, rtol=1e-5)
    assert both.settings["also"]["apg"]["agent"] == "apg"


@pytest.fixture
def counting_scheme():
    """A registered scheme ("equal" allocation) that counts how often it is traced."""
    traces = []

    @schemes.register("trace_counter")
    def counted(key, state, scenario):
        traces.append(1)
        return schemes.get_scheme("equal")(key, state, scenario)

    yield "trace_counter", traces
    del schemes.SCHEMES["trace_counter"]


def test_sweep_compiles_each_scheme_once(tmp_path, counting_scheme):
    """Every chunk has one shape (the last is padded), so a 2-chunk sweep traces and compiles
    each scheme's evaluation once, and a resumed or repeated sweep not at all."""
    name, traces = counting_scheme
    before = _evaluate_jit._cache_size()
    kw = dict(episodes=EPISODES, chunk_size=CHUNK, progress=False)  # chunks of 3 and 1 points
    rows = run_sweep(GRID, [name], tmp_path / "a", stop_after_chunks=1, **kw)
    assert len(rows) == 3 and len(traces) >= 1
    first = len(traces)
    rows = run_sweep(GRID, [name], tmp_path / "a", **kw)  # resumes: the second chunk
    assert len(rows) == 4 and len(traces) == first
    rows = run_sweep(GRID, [name], tmp_path / "b", **kw)  # both chunks afresh
    assert len(rows) == 4 and len(traces) == first
    assert _evaluate_jit._cache_size() == before + 1
    equal = [r for r in run_sweep(GRID, ["equal"], tmp_path / "c", **kw)]
    for a, b in zip(rows, equal, strict=True):
        np.testing.assert_allclose(a["cost_mean"], b["cost_mean"], rtol=1e-6)


@pytest.mark.slow
def test_drl_runner_takes_any_agent(tmp_path):
    """The drl hook trains and evaluates any registered agent (here TD3), and its chunk
    fingerprint names the agent."""
    config = agents.TD3Config(total_steps=200, log_every=100, learning_starts=50, batch_size=32)
    runner = drl_runner(config, seeds=2, episodes=16, train_seed=1, name="td3")
    assert runner.settings["agent"] == "td3"
    grid = Grid(axes={"B_max": (40e3, 60e3)})
    rows = run_sweep(grid, ["drl"], tmp_path, episodes=16, chunk_size=2, progress=False,
                     drl=runner)  # fmt: skip
    assert sorted({r["scheme"] for r in rows}) == ["td3", "td3_seed0", "td3_seed1"]
    assert all(np.isfinite(r["cost_mean"]) for r in rows)
    pooled = [r for r in rows if r["scheme"] == "td3"]
    assert [r["seeds"] for r in pooled] == [2, 2]


def test_csv_has_no_nan_tokens_and_names_nonfinite_fields(tmp_path):
    rows = [{"scheme": "a", "cost_mean": 1.5, "episode_return": None},
            {"scheme": "b", "cost_mean": float("nan"), "diff_mean": float("inf")}]  # fmt: skip
    write_csv(rows, tmp_path / "r.csv")
    text = (tmp_path / "r.csv").read_text()
    assert "nan" not in text.lower() and "inf" not in text.lower()
    assert text.splitlines() == [
        "scheme,cost_mean,episode_return,diff_mean,nonfinite_fields",
        "a,1.5,,,",
        "b,,,,cost_mean diff_mean",
    ]


def test_result_json_is_strict_json():
    from sc3jax.files import json_text

    payload = {"a": float("nan"), "b": np.float32(1.5), "c": np.array([1.0, np.inf]), "d": (1,)}
    text = json_text(payload, indent=None)
    assert text == '{"a": null, "b": 1.5, "c": [1.0, null], "d": [1]}'
    json.loads(text, parse_constant=lambda token: pytest.fail(f"non-strict token {token}"))


def test_grid_base_scenario_takes_the_sizes():
    grid = Grid(axes={"B_max": (2e4,)}, overrides={"num_sensors": 6})
    s = grid.scenario(grid.points()[0])
    assert s.num_sensors == 6 and float(s.B_max) == 2e4


def test_agent_axes_leave_the_scenario_and_become_per_agent_values():
    from sc3jax.agents import ppo
    from sc3jax.evaluation.sweep import agent_axes, point_hyperparameters

    assert set(ppo.TRACEABLE) <= set(agent_axes())
    grid = Grid(axes={"B_max": (40e3,), "learning_rate": (1e-4, 1e-3, 3e-3)})
    points = grid.points()
    assert grid.scenario(points[0]).to_dict() == grid.scenario(points[2]).to_dict()
    values = point_hyperparameters(points, 4, 2, ppo.PPOConfig())  # padded to 4, 2 seeds
    np.testing.assert_allclose(values["learning_rate"],
                               [1e-4, 1e-4, 1e-3, 1e-3, 3e-3, 3e-3, 3e-3, 3e-3])  # fmt: skip
    with pytest.raises(ValueError, match="learning_rate"):
        point_hyperparameters([{"learning_rate": 0.0}], 1, 1, ppo.PPOConfig())


@pytest.mark.slow  # a 2-value learning-rate axis, then the two values as separate sweeps
def test_learning_rate_axis_equals_separate_sweeps(tmp_path):
    from sc3jax.agents import ppo

    config = ppo.PPOConfig(total_steps=512, num_steps=256, minibatch_size=128, epochs=2)
    kw = dict(episodes=16, chunk_size=2, progress=False)
    rates = (1e-4, 3e-3)
    grid = Grid(axes={"B_max": (40e3,), "learning_rate": rates})
    rows = run_sweep(grid, ["drl"], tmp_path / "axis", drl=drl_runner(config, seeds=1,
                     episodes=16), **kw)  # fmt: skip
    by_rate = {r["learning_rate"]: r["cost_mean"] for r in rows if r["scheme"] == "drl"}
    for rate in rates:
        single = dataclasses.replace(config, learning_rate=rate)
        alone = run_sweep(Grid(axes={"B_max": (40e3,)}), ["drl"], tmp_path / str(rate),
                          drl=drl_runner(single, seeds=1, episodes=16), **kw)  # fmt: skip
        cost = next(r["cost_mean"] for r in alone if r["scheme"] == "drl")
        np.testing.assert_allclose(by_rate[rate], cost, rtol=2e-3)
    assert by_rate[rates[0]] != by_rate[rates[1]]
