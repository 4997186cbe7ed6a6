"""Beyond one device and one process (sc3jax.devices): train_many and segmented training
shard their seeds over the devices (a device's block of one seed unbatched) and match one
device; a sweep and a training run as 2
processes with jax.distributed (gloo CPU collectives) write the same files as one process
with the same 2 devices (the training also when resumed as 2 processes); and the
distributed flags are checked before anything starts."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sc3jax
from sc3jax import devices
from sc3jax.cli import main

SWEEP = ["sweep", "--grid", "B_max=40e3,60e3", "--grid", "sigma_w2=0.1,0.5,1.0",
         "--schemes", "equal", "greedy", "--episodes", "16", "--chunk-size", "4"]  # fmt: skip


def _env(device_count: int | None = None) -> dict[str, str]:
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)
    if device_count is not None:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={device_count}"
    return env


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


def test_pad_spread_and_first_round_trip_on_the_visible_devices():
    tree = {"x": np.arange(5.0), "y": np.ones((5, 2))}
    padded = devices.pad_leading(tree, 8)
    np.testing.assert_array_equal(padded["x"], [0, 1, 2, 3, 4, 4, 4, 4])
    mesh = devices.batch_mesh()
    spread = devices.spread(tree, mesh)
    assert spread["x"].shape[0] == devices.padded_size(5, mesh)
    assert spread["x"].sharding.spec == jax.sharding.PartitionSpec(devices.AXIS)
    back = devices.to_host(devices.first(spread, 5))
    np.testing.assert_array_equal(back["x"], tree["x"])
    assert devices.is_primary() and devices.primary_says(True) and not devices.primary_says(False)


def _reduced_shapes(fn, *args) -> list[tuple[int, ...]]:
    """The operand shapes of every sum in fn's program (batched or not)."""
    jaxpr = jax.make_jaxpr(fn)(*args)
    return [v.aval.shape for e in jaxpr.eqns for v in e.invars if e.primitive.name == "reduce_sum"]


def _summed(x, scale):
    return {"total": jnp.sum(x) * scale, "x": x, "constant": 1.0}  # a Python float too


def test_map_leading_runs_a_batch_of_one_unbatched_and_otherwise_equals_vmap():
    x, scale = jnp.arange(6.0).reshape(2, 3), jnp.float32(2.0)
    mapped = devices.map_leading(_summed, in_axes=(0, None))
    assert _reduced_shapes(mapped, x[:1], scale) == [(3,)]  # no batch axis of length 1
    assert _reduced_shapes(mapped, x, scale) == [(2, 3)]  # vmapped
    one = jax.jit(mapped)(x[:1], scale)
    assert one["total"].shape == (1,) and one["x"].shape == (1, 3) and one["constant"] == 1.0
    np.testing.assert_array_equal(one["total"], [6.0])
    for got, want in zip(jax.tree.leaves(jax.jit(mapped)(x, scale)),
                         jax.tree.leaves(jax.vmap(_summed, in_axes=(0, None))(x, scale)),
                         strict=True):  # fmt: skip
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("n", [1, 3])
def test_map_blocks_maps_each_devices_block(n):
    mesh = devices.batch_mesh()
    x = devices.spread(jnp.arange(3.0 * n).reshape(n, 3), mesh)
    out = jax.jit(devices.map_blocks(_summed, mesh, in_axes=(0, None)))(x, jnp.float32(2.0))
    assert out["total"].shape == (devices.padded_size(n, mesh),)
    np.testing.assert_array_equal(devices.first(out, n)["total"], 2.0 * np.sum(x[:n], axis=1))


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--coordinator", "localhost:1234"], "give all three or none"),
        (["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"],
         "--coordinator: must be HOST:PORT"),
        (["--coordinator", "h:70000", "--num-processes", "2", "--process-id", "0"],
         "--coordinator: must be HOST:PORT"),
        (["--coordinator", "h:1234", "--num-processes", "0", "--process-id", "0"],
         "--num-processes: must be an integer >= 1"),
        (["--coordinator", "h:1234", "--num-processes", "2", "--process-id", "2"],
         r"--process-id: must be an integer in \[0, 1\]"),
    ],
)  # fmt: skip
@pytest.mark.parametrize(
    "command", [SWEEP, ["train", "--total-steps", "1024"]], ids=["sweep", "train"]
)
def test_bad_distributed_flags_are_one_line_and_exit_2(command, flags, message, tmp_path, capsys):
    assert main([*command, "--out", str(tmp_path / "out"), *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("sc3jax: error: ")
    assert re.search(message, err), err
    assert not (tmp_path / "out").exists()  # refused before anything was computed


def test_initialize_distributed_refuses_bad_arguments_before_jax_starts():
    for args in [("localhost:", 2, 0), ("localhost:8", True, 0), ("localhost:8", 2, -1),
                 ("localhost:8", 2, True)]:  # fmt: skip
        with pytest.raises(ValueError, match="--"):
            sc3jax.initialize_distributed(*args)


_SEEDS_SCRIPT = textwrap.dedent("""
    import json, sys, tempfile, sc3jax
    sc3jax.configure_cpu(devices=int(sys.argv[1]))
    import jax, numpy as np
    from sc3jax import agents, devices
    from sc3jax.agents import core, ppo
    from sc3jax.evaluation import trainer
    from sc3jax.loop import scenario as sc
    config = ppo.PPOConfig(total_steps=5 * 128, num_envs=4, num_steps=32, minibatch_size=64,
                           epochs=2)
    scenario = sc.paper_scenario(B_max=40e3, horizon=20)
    keys = jax.random.split(jax.random.key(3), 3)  # 3 seeds: padded to 4 on 2 devices
    options = core.options_key(core.FAST_COMPILE)
    mesh = devices.batch_mesh()  # train_many's program: each device maps its block
    program = core.compiled_train(agents.spec_of(config).make_train, config, True, options,
                                  (), mesh)
    placed = devices.spread((keys, core.broadcast_scenarios(scenario, 3)), mesh)
    shards = [s.data.shape[0] for s in jax.tree.leaves(program(*placed))[0].addressable_shards]
    _, metrics = agents.train_many(keys, scenario, config, compiler_options=core.FAST_COMPILE)
    # 2 seeds: one per device on 2 devices (each runs unbatched), vmapped on one
    _, pair = agents.train_many(keys[:2], scenario, config, compiler_options=core.FAST_COMPILE)
    plan = trainer.SegmentPlan(checkpoint_every=2, eval_episodes=8, eval_seed=5,
                               tensorboard=False)
    run = trainer.train_in_segments(tempfile.mkdtemp(), keys, scenario, config, plan,
                                    compiler_options=core.FAST_COMPILE)
    print(json.dumps({"shards": shards, "many": np.asarray(metrics["cost"]).tolist(),
                      "pair": np.asarray(pair["cost"]).tolist(),
                      "segments": run.metrics["cost"].tolist(), "curve": run.curve}))
""")


@pytest.mark.slow  # two fresh interpreters, each compiling PPO twice
def test_seeds_are_sharded_over_two_devices_and_match_one_device():
    out = {}
    for count in (1, 2):
        done = subprocess.run([sys.executable, "-c", _SEEDS_SCRIPT, str(count)], env=_env(),
                              capture_output=True, text=True, check=True)  # fmt: skip
        out[count] = json.loads(done.stdout.strip().splitlines()[-1])
    assert out[1]["shards"] == [3] and out[2]["shards"] == [2, 2]  # 2 devices: 3 seeds + 1 copy
    for name in ("many", "segments", "pair"):  # per-device batches: float32 rounding only
        assert np.shape(out[2][name]) == (2 if name == "pair" else 3, 5)
        np.testing.assert_allclose(out[2][name], out[1][name], rtol=1e-5, err_msg=name)
    for one, two in zip(out[1]["curve"], out[2]["curve"], strict=True):
        assert one["records"] == two["records"]
        np.testing.assert_allclose(two["eval_cost_seeds"], one["eval_cost_seeds"], rtol=1e-5)


_EPISODES_SCRIPT = textwrap.dedent("""
    import json, sc3jax
    sc3jax.configure_cpu(devices=2)
    import jax, numpy as np
    from sc3jax import devices
    from sc3jax.evaluation import episode_metrics, evaluate
    from sc3jax.loop import scenario as sc
    scenario = sc.paper_scenario(B_max=40e3, horizon=20)
    key = jax.random.key(4)
    keys = jax.jit(lambda k: devices.spread_locally(jax.random.split(k, 5)))(key)
    one_device = jax.jit(lambda s, k: episode_metrics(s, "equal", k, 5)["cost"])
    split = evaluate(scenario, "equal", key, 5, split_episodes=True)
    print(json.dumps({"shards": [s.data.shape[0] for s in keys.addressable_shards],
                      "spread": split.episode_cost.tolist(),
                      "one": np.asarray(one_device(scenario, key)).tolist()}))
""")


@pytest.mark.slow  # a fresh 2-device interpreter compiling two evaluations (~20 s)
def test_evaluate_splits_the_episodes_over_the_devices_and_plays_the_same_ones():
    done = subprocess.run([sys.executable, "-c", _EPISODES_SCRIPT], env=_env(),
                          capture_output=True, text=True, check=True)  # fmt: skip
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["shards"] == [3, 3]  # 5 episodes and a copy of the last, dropped after
    assert len(out["spread"]) == 5
    # the same keys (other keys give other initial states: costs apart by far more)
    np.testing.assert_allclose(out["spread"], out["one"], rtol=1e-5)


#: A sweep whose drl hook trains: 2 points, one per process (each device's block of one).
DRL_SWEEP = ["sweep", "--grid", "B_max=40e3,60e3", "--schemes", "equal", "drl", "--episodes",
             "8", "--chunk-size", "2", "--seeds", "1", "--algo", "apg", "--total-steps", "256",
             "--num-envs", "8", "--window", "8"]  # fmt: skip


@pytest.mark.slow  # three interpreters, each compiling the sweep
@pytest.mark.parametrize(
    ("arguments", "rows", "chunks"),
    [(SWEEP, 6 * 2, 2), (DRL_SWEEP, 2 * 3, 1)],  # equal, greedy; equal, drl, drl_seed0
    ids=["baselines", "drl"],
)
def test_a_sweep_as_two_processes_writes_the_csv_of_one_process(
    tmp_path: Path, arguments: list[str], rows: int, chunks: int
):
    command = [sys.executable, "-m", "sc3jax", *arguments]
    one = subprocess.run([*command, "--out", str(tmp_path / "one")], env=_env(2),
                         capture_output=True, text=True)  # fmt: skip
    assert one.returncode == 0, one.stderr[-2000:]
    flags = ["--out", str(tmp_path / "two"), "--coordinator", f"localhost:{_free_port()}",
             "--num-processes", "2"]  # fmt: skip
    workers = [subprocess.Popen([*command, *flags, "--process-id", str(i)], env=_env(1),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
               for i in (1, 0)]  # fmt: skip
    for worker in workers:
        _, err = worker.communicate(timeout=600)
        assert worker.returncode == 0, err[-2000:]
    expected = (tmp_path / "one" / "results.csv").read_text()
    assert (tmp_path / "two" / "results.csv").read_text() == expected
    assert len(expected.splitlines()) == 1 + rows  # header, points x row names
    written = sorted(p.name for p in (tmp_path / "two" / "chunks").iterdir())
    assert written == [f"chunk_{c:04d}.json" for c in range(chunks)]  # once, by process 0


def _as_two_processes(arguments: list[str]) -> None:
    """`sc3jax ARGUMENTS` as 2 processes of one device each (process 1 started first)."""
    flags = ["--coordinator", f"localhost:{_free_port()}", "--num-processes", "2"]
    command = [sys.executable, "-m", "sc3jax", *arguments, *flags]
    workers = [subprocess.Popen([*command, "--process-id", str(i)], env=_env(1),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
               for i in (1, 0)]  # fmt: skip
    for worker in workers:
        _, err = worker.communicate(timeout=600)
        assert worker.returncode == 0, err[-2000:]


def _evaluation(run: Path) -> dict:
    """evaluation.json less what differs between runs (the clock, where it resumed)."""
    payload = json.loads((run / "evaluation.json").read_text())
    for name in ("train_seconds", "resumed_from"):
        payload["config"].pop(name)
    return payload


@pytest.mark.slow  # four interpreters, each compiling APG and the evaluation
def test_train_as_two_processes_and_resumed_so_equals_one_process(tmp_path: Path):
    train = ["train", "--total-steps", "4096", "--num-envs", "16", "--window", "8",
             "--seeds", "3", "--episodes", "16", "--eval-episodes", "8",
             "--checkpoint-every", "16", "--baselines", "equal", "--quiet"]  # fmt: skip
    one = subprocess.run([sys.executable, "-m", "sc3jax", *train, "--out", str(tmp_path / "one")],
                         env=_env(2), capture_output=True, text=True)  # fmt: skip
    assert one.returncode == 0, one.stderr[-2000:]
    two = tmp_path / "two"
    _as_two_processes([*train, "--out", str(two)])
    expected = (tmp_path / "one" / "metrics.csv").read_text()
    assert (two / "metrics.csv").read_text() == expected
    assert _evaluation(two) == _evaluation(tmp_path / "one")
    preset = sc3jax.agents.get_agent("apg").default_preset  # the default agent, written out
    assert json.loads((two / "run.json").read_text())["argv"][-4:] == [
        "--algo",
        "apg",
        "--preset",
        preset,
    ]  # no process flags: resumable in any layout
    assert sorted(p.name for p in (two / "checkpoints").iterdir()) == ["16", "32"]
    # lose the last segment and the results, then resume as 2 processes from segment 1
    for name in ("checkpoints/32", "metrics.csv", "evaluation.json"):
        shutil.rmtree(two / name) if (two / name).is_dir() else (two / name).unlink()
    _as_two_processes(["train", "--resume", str(two), "--quiet"])
    assert (two / "metrics.csv").read_text() == expected
    assert _evaluation(two) == _evaluation(tmp_path / "one")
    assert json.loads((two / "evaluation.json").read_text())["config"]["resumed_from"] == 16


def test_run_files_keep_no_machine_flags():
    from sc3jax.cli import _without_machine_flags

    argv = ["--seeds", "2", "--coordinator", "h:1", "--process-id=1", "--num-processes", "2",
            "--compile-cache", "/c", "--quiet", "--compile-cache=none"]  # fmt: skip
    assert _without_machine_flags(argv) == ["--seeds", "2", "--quiet"]
