"""Fault tests (SIGKILL in a subprocess): after a killed `sweep`, `train` or `evaluate
--out`, every file on disk is complete and valid or absent (temporaries aside), and a rerun
completes. Slow: each starts fresh interpreters that compile."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

CLI = [sys.executable, "-m", "sc3jax.cli"]


def _kill_when(argv: list[str], ready, timeout: float = 300.0) -> None:
    """Start `argv`, SIGKILL it as soon as `ready()` holds (or it ends / times out)."""
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "PYTHONWARNINGS": "ignore"})  # fmt: skip
    start = time.monotonic()
    while proc.poll() is None and not ready() and time.monotonic() - start < timeout:
        time.sleep(0.05)
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait()


def _final_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file() and ".tmp" not in p.name]


def test_killed_sweep_leaves_valid_chunks_and_resumes(tmp_path):
    argv = [*CLI, "sweep", "--grid", "B_max=20e3,30e3,40e3,50e3,60e3,80e3", "--schemes",
            "equal", "--episodes", "8", "--chunk-size", "2"]  # fmt: skip
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    chunks = killed / "chunks"
    _kill_when([*argv, "--out", str(killed)], lambda: len(list(chunks.glob("chunk_*.json"))) >= 1)
    for path in _final_files(killed):  # the sweep may also have finished before the kill
        if path.parent == chunks:
            assert set(json.loads(path.read_text())) >= {"fingerprint", "rows", "sha256"}, path
        elif path.suffix == ".json":
            json.loads(path.read_text())
    assert subprocess.run([*argv, "--out", str(killed)], capture_output=True).returncode == 0
    assert subprocess.run([*argv, "--out", str(clean)], capture_output=True).returncode == 0
    assert (killed / "results.csv").read_text() == (clean / "results.csv").read_text()


@pytest.mark.parametrize("delay", [4.0, 12.0])
def test_killed_train_leaves_nothing_half_written_and_reruns(tmp_path, delay):
    from sc3jax.agents import checkpoint

    out = tmp_path / "run"
    argv = [*CLI, "train", "--algo", "ppo", "--total-steps", "512", "--num-steps", "128",
            "--minibatch-size", "64", "--epochs", "1", "--episodes", "4", "--baselines", "equal",
            "--quiet", "--out", str(out)]  # fmt: skip
    deadline = time.monotonic() + delay
    _kill_when(argv, lambda: time.monotonic() > deadline)
    for path in _final_files(out):
        if path.suffix == ".json":
            json.loads(path.read_text())
    if (out / "checkpoint" / "meta.json").exists():  # meta.json is written last
        checkpoint.load(out / "checkpoint")
    rerun = subprocess.run([*argv, "--overwrite"], capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    checkpoint.load(out / "checkpoint")
    json.loads((out / "evaluation.json").read_text())


def test_killed_evaluate_leaves_the_file_complete_or_absent(tmp_path):
    out = tmp_path / "r.json"
    argv = [*CLI, "evaluate", "--schemes", "equal", "sensing", "--episodes", "16", "--out",
            str(out)]  # fmt: skip
    deadline = time.monotonic() + 6.0
    _kill_when(argv, lambda: time.monotonic() > deadline)
    if out.exists():
        assert set(json.loads(out.read_text())["results"]) == {"equal", "sensing"}
    assert subprocess.run([*argv, "--overwrite"], capture_output=True).returncode == 0
    assert set(json.loads(out.read_text())["results"]) == {"equal", "sensing"}
