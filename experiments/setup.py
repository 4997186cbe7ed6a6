"""Set-up of an experiment script: CPU configuration, common options, output files, run info.

Nothing here runs at import. A script's `main()` calls `configure_cpu()` first, before
any JAX computation: single-threaded Eigen (several times faster for the loop's tiny
matrix products) and, for the figure scripts, one XLA host device per available core
(at most 8), over which `run_sweep` shards each chunk's points (one vmapped program
runs on one core). Flags the user already set in `XLA_FLAGS` win.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import sc3jax
from sc3jax.files import json_text, versions, write_atomic

#: Most XLA host devices a figure script asks for.
MAX_DEVICES = 8


def host_devices() -> int:
    """One device per core available to this process, at most `MAX_DEVICES`."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_DEVICES))


def configure_cpu(sharded: bool = True) -> str:
    """`sc3jax.configure_cpu`, with `host_devices()` devices when `sharded` (the figure
    scripts' sweeps); returns the resulting `XLA_FLAGS`. Call before JAX computes."""
    return sc3jax.configure_cpu(devices=host_devices() if sharded else None)


def seed_int(text: str) -> int:
    """An argparse type: an integer in jax.random.key's range (`sc3jax.cli.SEED_RANGE`),
    else argparse's usage error naming the flag and the range (exit status 2)."""
    from sc3jax.cli import seed_range_problem

    try:
        value: int | str = int(text)
    except ValueError:
        value = text  # not an integer: seed_range_problem says so
    problem = seed_range_problem(value)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return value


def parse_args(
    description: str,
    argv: Sequence[str] | None = None,
    add: Callable[[argparse.ArgumentParser], None] | None = None,
    *,
    name: str,
) -> argparse.Namespace:
    """The common options (`--quick`, `--out`, `--seed`, `--chunk-size`, `--quiet`), plus
    any that `add(parser)` adds; `argv=None` reads sys.argv. A flag argparse refuses (a
    type, a choice, a seed out of range) is one line "name: error: ..." and exit status 2,
    as a `usage_error`."""
    from sc3jax.cli import OneLineParser

    p = OneLineParser(prog=name, description=description)
    p.add_argument("--quick", action="store_true", help="tiny budgets (CI smoke run)")
    p.add_argument("--out", default=None, help="output directory (default runs/<figure>)")
    p.add_argument("--seed", type=seed_int, default=0, help="evaluation and training seed")
    p.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help="grid points per compiled program (default: budget's; rounded up to a "
        "multiple of the device count); each trains points x seeds agents at once",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    if add is not None:
        add(p)
    return p.parse_args(None if argv is None else list(argv))


def usage_error(script: str, message: str) -> None:
    """Bad input: one line "script: message" on stderr, exit status 2 (nothing computed)."""
    print(f"{script}: {message}", file=sys.stderr)
    raise SystemExit(2)


def out_dir(args: argparse.Namespace, name: str) -> Path:
    """`args.out` (default runs/<name>), created."""
    path = Path(args.out or Path("runs") / name)
    path.mkdir(parents=True, exist_ok=True)
    return path


def output_paths(out: Path, name: str) -> dict[str, Path]:
    """`<name>.csv`, `<name>.png`, `<name>.json` in `out`."""
    return {k: out / f"{name}.{k}" for k in ("csv", "png", "json")}


def write_json(path: Path, payload: dict) -> None:
    """Write `payload` as JSON atomically (temporary file, then rename)."""
    write_atomic(path, json_text(payload))


def write_rows_csv(path: Path, rows: Sequence[dict]) -> None:
    """Write `rows` (dicts) as CSV atomically: the first row's columns first, then any
    column only later rows have (sorted); a missing value is an empty field."""
    import csv

    from sc3jax.files import atomic_target

    fields = sorted({k for r in rows for k in r}, key=lambda k: (k not in rows[0], k))
    with atomic_target(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)


def run_fresh(script: str, argv: Sequence[str], env: dict[str, str] | None = None) -> Any:
    """`python -m experiments.<script> <argv>` in a fresh interpreter (XLA reads its flags
    once per process), with `env` for its environment; returns the JSON of its last line of
    output. A failed run raises RuntimeError with the end of its stderr."""
    done = subprocess.run([sys.executable, "-m", f"experiments.{script}", *argv], env=env,
                          capture_output=True, text=True, check=False)  # fmt: skip
    if done.returncode != 0:
        raise RuntimeError(f"{script} {' '.join(argv)} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


class Timer:
    """``with Timer() as t: ...``; then `t.seconds` is the wall time of the block."""

    def __enter__(self) -> Timer:
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.seconds = time.perf_counter() - self.start


class RunClock:
    """Wall time and machine load of a whole run, from its creation on."""

    def __init__(self) -> None:
        self.started, self.load_start = time.perf_counter(), load_average()

    def seconds(self) -> float:
        return time.perf_counter() - self.started

    def info(self, quick: bool, budget: dict[str, Any]) -> dict[str, Any]:
        """What a figure's JSON records about the run: mode, budget, wall time, devices,
        XLA flags, package versions and the load average at the start and the end."""
        import jax

        return {"quick": bool(quick), "budget": budget, "wall_seconds": self.seconds(),
                "devices": [str(d) for d in jax.devices()],
                "xla_flags": os.environ.get("XLA_FLAGS", ""), "versions": versions(),
                "load_average_start": self.load_start,
                "load_average_end": load_average()}  # fmt: skip
