"""Training in segments (sc3jax.evaluation.trainer): resume bit-identical, TensorBoard
events that hold every metric, the evaluation curve and best/, and (slow) `sc3jax train`
killed with SIGKILL, then resumed."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from sc3jax import agents
from sc3jax.agents import checkpoint, core, ppo
from sc3jax.evaluation import evaluate, trainer
from sc3jax.loop import scenario as sc

#: 5 records (PPO updates) of 128 env steps; segments of 2 records: 2 + 2 + 1.
TINY = ppo.PPOConfig(total_steps=5 * 128, num_envs=4, num_steps=32, minibatch_size=64, epochs=2)
PLAN = trainer.SegmentPlan(checkpoint_every=2, eval_episodes=8, eval_seed=5)


@pytest.fixture(scope="module")
def scenario():
    return sc.paper_scenario(B_max=40e3, horizon=20)


@pytest.fixture(scope="module")
def keys():
    return jax.random.split(jax.random.key(3), 2)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory, keys, scenario):
    run_dir = tmp_path_factory.mktemp("full")
    run = trainer.train_in_segments(run_dir, keys, scenario, TINY, PLAN,
                                    compiler_options=core.FAST_COMPILE)  # fmt: skip
    return run_dir, run


def _same(tree_a, tree_b) -> bool:
    leaves = zip(jax.tree.leaves(tree_a), jax.tree.leaves(tree_b), strict=True)
    return all(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True) for a, b in leaves)


def test_segments_cover_the_run_and_save_every_segment(full_run):
    run_dir, run = full_run
    assert run.resumed_from == 0
    assert {k: v.shape for k, v in run.metrics.items()}["cost"] == (2, 5)
    np.testing.assert_array_equal(run.metrics["env_steps"][0], 128 * np.arange(1, 6))
    assert [p["records"] for p in run.curve] == [2, 4, 5]
    assert trainer.latest_segment(run_dir) == 5
    assert sorted(os.listdir(run_dir / trainer.CHECKPOINTS)) == ["4", "5"]  # max_to_keep 2


@pytest.mark.slow  # trains the run's last segments again
def test_resume_from_an_earlier_segment_is_bit_identical(full_run, tmp_path, keys, scenario):
    """A run whose last saved segment is records = 4 (as if killed during the last
    segment) resumes to the same states, metrics, curve and best as the run not stopped."""
    run_dir, run = full_run
    copy = tmp_path / "killed"
    shutil.copytree(run_dir, copy)
    shutil.rmtree(copy / trainer.CHECKPOINTS / "5")
    resumed = trainer.train_in_segments(copy, keys, scenario, TINY, PLAN, resume=True,
                                        compiler_options=core.FAST_COMPILE)  # fmt: skip
    assert resumed.resumed_from == 4
    assert _same(jax.random.key_data(resumed.states.key), jax.random.key_data(run.states.key))
    assert _same(resumed.states.replace(key=0), run.states.replace(key=0))
    assert _same(resumed.metrics, run.metrics)
    assert resumed.curve == run.curve and resumed.best_records == run.best_records


def test_a_finished_run_resumes_to_itself_without_training(full_run, keys, scenario):
    run_dir, run = full_run
    again = trainer.train_in_segments(run_dir, keys, scenario, TINY, PLAN, resume=True,
                                      compiler_options=core.FAST_COMPILE)  # fmt: skip
    assert again.resumed_from == 5 and _same(again.metrics, run.metrics)


def test_tensorboard_events_hold_every_metric(full_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir, run = full_run
    events = EventAccumulator(str(run_dir / trainer.TENSORBOARD))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    for name in run.metrics:
        if name != "env_steps":
            assert {f"train/{name}", f"train_seed0/{name}", f"train_seed1/{name}"} <= tags
    steps = run.metrics["env_steps"].max(axis=0)
    cost = events.Scalars("train/cost")
    assert [e.step for e in cost] == steps.tolist()
    np.testing.assert_allclose([e.value for e in cost], run.metrics["cost"].mean(axis=0),
                               rtol=1e-6)  # fmt: skip
    seed1 = events.Scalars("train_seed1/value_loss")
    np.testing.assert_allclose([e.value for e in seed1], run.metrics["value_loss"][1], rtol=1e-6)
    curve = events.Scalars("eval/cost")
    assert [e.step for e in curve] == [p["env_steps"] for p in run.curve]
    np.testing.assert_allclose([e.value for e in curve], [p["eval_cost"] for p in run.curve],
                               rtol=1e-6)  # fmt: skip


def _wandb_records(path: Path) -> list[bytes]:
    """The protobuf records of a .wandb file: a 7-byte header, then LevelDB-log blocks of
    32 KiB holding records cut into FULL/FIRST/MIDDLE/LAST chunks with 7-byte headers."""
    data, block, records, pending = path.read_bytes(), 32768, [], b""
    assert data[:4] == b":W&B"
    position = 7
    while position + 7 <= len(data):
        if block - position % block < 7:  # too little room for a header: padding
            position += block - position % block
            continue
        _, length, kind = struct.unpack("<IHB", data[position : position + 7])
        chunk = data[position + 7 : position + 7 + length]
        position += 7 + length
        if kind in (1, 2):  # FULL, FIRST
            pending = chunk
        elif kind in (3, 4):  # MIDDLE, LAST
            pending += chunk
        if kind in (1, 4):
            records.append(pending)
    return records


def _wandb_history(run_dir: Path) -> list[dict]:
    """The history rows of the offline W&B run under run_dir."""
    from wandb.proto import wandb_internal_pb2

    (path,) = (run_dir / trainer.WANDB).glob("offline-run-*/run-*.wandb")
    rows = []
    for data in _wandb_records(path):
        record = wandb_internal_pb2.Record()
        record.ParseFromString(data)
        if record.WhichOneof("record_type") == "history":
            rows.append({item.key or "/".join(item.nested_key): json.loads(item.value_json)
                         for item in record.history.item})  # fmt: skip
    return rows


def test_wandb_offline_run_holds_every_metric(full_run, tmp_path, keys, scenario, monkeypatch):
    pytest.importorskip("wandb")  # the `wandb` extra (make test-all installs it)
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    plan = dataclasses.replace(PLAN, tensorboard=False, wandb_project="sc3jax-test")
    run = trainer.train_in_segments(tmp_path, keys, scenario, TINY, plan,
                                    compiler_options=core.FAST_COMPILE)  # fmt: skip
    assert _same(run.metrics, full_run[1].metrics)  # the same run, other sinks
    rows = _wandb_history(tmp_path)
    steps = run.metrics["env_steps"].max(axis=0)
    cost = [(row["_step"], row["train/cost"]) for row in rows if "train/cost" in row]
    assert [step for step, _ in cost] == steps.tolist()
    np.testing.assert_allclose([v for _, v in cost], run.metrics["cost"].mean(axis=0), rtol=1e-6)
    for name in run.metrics:
        if name != "env_steps":
            assert any(f"train_seed1/{name}" in row for row in rows), name
    curve = [row["eval/cost"] for row in rows if "eval/cost" in row]
    np.testing.assert_allclose(curve, [p["eval_cost"] for p in run.curve], rtol=1e-6)


@pytest.mark.slow  # loads best/ and compiles its evaluation
def test_best_holds_the_policies_of_the_lowest_evaluation(full_run, scenario):
    """best/ evaluated again on the run's evaluation draws gives the curve's minimum, at
    the curve's best record count."""
    run_dir, run = full_run
    costs = [p["eval_cost"] for p in run.curve]
    assert run.best_records == run.curve[int(np.argmin(costs))]["records"]
    states, config, _ = checkpoint.load(run_dir / trainer.BEST)
    assert config == TINY and int(states.update[0]) == run.best_records
    key = jax.random.PRNGKey(PLAN.eval_seed)
    again = [evaluate(scenario, agents.as_scheme(agents.select_agent(states, i), config), key,
                      episodes=PLAN.eval_episodes).cost_mean for i in range(2)]  # fmt: skip
    assert np.mean(again) == pytest.approx(min(costs), rel=1e-6)


def test_plan_segment_length():
    assert trainer.SegmentPlan().segment_length(195) == 20  # a tenth, rounded up
    assert trainer.SegmentPlan(checkpoint_every=500).segment_length(195) == 195
    assert trainer.SegmentPlan(checkpoint_every=7).segment_length(195) == 7


# --------------------------------------------------------------------------- slow: the CLI

TRAIN_FLAGS = ["train", "--algo", "ppo", "--total-steps", "1280", "--num-envs", "4",
               "--num-steps", "32", "--minibatch-size", "64", "--epochs", "2", "--episodes", "16",
               "--baselines", "equal", "--checkpoint-every", "1", "--eval-episodes", "8",
               "--quiet"]  # fmt: skip


def _train(*extra: str, cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sc3jax", *TRAIN_FLAGS, *extra], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip


def _results(run_dir: Path) -> dict:
    payload = json.loads((run_dir / "evaluation.json").read_text())
    for name in ("train_seconds", "resumed_from"):
        payload["config"].pop(name)
    return payload


@pytest.mark.slow
def test_train_killed_with_sigkill_then_resumed_equals_an_uninterrupted_run(tmp_path):
    whole = _train("--out", "whole", cwd=tmp_path)
    killed = _train("--out", "killed", cwd=tmp_path)
    deadline = time.monotonic() + 600
    while trainer.latest_segment(tmp_path / "killed") in (None, 0, 1, 2):
        assert killed.poll() is None and time.monotonic() < deadline, killed.communicate()
        time.sleep(0.05)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    saved = trainer.latest_segment(tmp_path / "killed")
    assert saved is not None and 3 <= saved < 10, saved  # killed mid-run
    assert not (tmp_path / "killed" / "evaluation.json").exists()
    resumed = subprocess.run([sys.executable, "-m", "sc3jax", "train", "--resume", "killed"],
                             cwd=tmp_path, capture_output=True, text=True, timeout=900)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    assert f"resumed after {saved} records" in resumed.stdout
    assert whole.wait(timeout=900) == 0, whole.communicate()
    assert _results(tmp_path / "killed") == _results(tmp_path / "whole")
    assert (tmp_path / "killed" / "metrics.csv").read_bytes() == (
        tmp_path / "whole" / "metrics.csv"
    ).read_bytes()


@pytest.mark.slow  # compiles sc3jax evaluate --checkpoint
def test_evaluate_checkpoint_reproduces_the_curve_at_best(full_run, tmp_path, capsys):
    """`sc3jax evaluate --checkpoint DIR/best --scenario DIR/best/scenario.json` on the
    run's evaluation draws gives each seed's cost of the curve's best point."""
    from sc3jax.cli import main

    run_dir, run = full_run
    best = run_dir / trainer.BEST
    out = tmp_path / "e.json"
    argv = ["evaluate", "--checkpoint", str(best), "--scenario", str(best / "scenario.json"),
            "--episodes", str(PLAN.eval_episodes), "--seed", str(PLAN.eval_seed),
            "--schemes", "equal", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert "drl_seed1" in capsys.readouterr().out
    results = json.loads(out.read_text())["results"]
    point = next(p for p in run.curve if p["records"] == run.best_records)
    for i, cost in enumerate(point["eval_cost_seeds"]):
        assert results[f"drl_seed{i}"]["cost_mean"] == pytest.approx(cost, rel=1e-6)
    assert set(results) == {"drl", "drl_seed0", "drl_seed1", "equal"}


def test_bad_wandb_flags_are_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    import importlib.util

    from sc3jax.cli import main

    real_find_spec = importlib.util.find_spec

    def find_spec(name, *args):  # as if the wandb extra were not installed
        return None if name == "wandb" else real_find_spec(name, *args)

    monkeypatch.setattr(importlib.util, "find_spec", find_spec)
    for project, message in ((" ", "--wandb: give a project name"),
                             ("p", "--wandb: needs the wandb package")):  # fmt: skip
        assert main(["train", "--wandb", project, "--out", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("sc3jax: error: ")
        assert message in err
    assert not (tmp_path / "run").exists()  # refused before anything was written
