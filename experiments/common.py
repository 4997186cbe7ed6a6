"""Shared plumbing of the figure scripts: arguments, budgets, sweep, CSV/PNG/JSON output."""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# Tiny batched matrix products run far faster single-threaded (see sc3jax.ppo docs).
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

#: Schemes of every cost figure (SPEC §5).
COST_SCHEMES = ("drl", "equal", "sensing", "communication", "greedy", "full")
LABELS = {
    "drl": "DRL (PPO)",
    "equal": "Equal",
    "sensing": "Sensing-based",
    "communication": "Communication-based",
    "greedy": "Greedy (myopic)",
    "full": "Full bandwidth (reference)",
    "scheduling": "DRL scheduling",
}
MARKERS = dict(zip(LABELS, "os^vDx*", strict=True))


def parse_args(description: str) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="tiny budgets (CI smoke run)")
    p.add_argument("--out", default=None, help="output directory (default runs/<figure>)")
    p.add_argument("--seed", type=int, default=0, help="evaluation / training seed")
    return p.parse_args()


def budget(quick: bool) -> dict[str, Any]:
    """Training and evaluation budgets: the paper's in full mode, tiny with --quick."""
    if quick:
        return {"total_steps": 2048, "num_steps": 256, "seeds": 1, "episodes": 20}
    return {"total_steps": 400_000, "num_steps": 2048, "seeds": 3, "episodes": 1000}


def out_dir(args: argparse.Namespace, name: str) -> Path:
    path = Path(args.out or Path("runs") / name)
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_json(path: Path, payload: dict) -> None:
    path.write_text(json.dumps(payload, indent=1, default=float))


def plot_lines(
    rows: Sequence[dict],
    x: str,
    y: str,
    path: Path,
    *,
    xlabel: str,
    ylabel: str,
    title: str = "",
    x_transform: Callable[[float], float] = float,
    logy: bool = False,
    group: str = "scheme",
    err: str | None = "cost_ci95",
) -> None:
    """One line per `group` value with error bars (95% CI) — the paper's figure style."""
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for g in dict.fromkeys(r[group] for r in rows):
        pts = sorted((r for r in rows if r[group] == g), key=lambda r: float(r[x]))
        xs = [x_transform(float(r[x])) for r in pts]
        ys = [float(r[y]) for r in pts]
        es = [float(r[err]) for r in pts] if err else None
        label = LABELS.get(str(g), str(g))
        ax.errorbar(xs, ys, yerr=es, marker=MARKERS.get(str(g), "o"), capsize=3, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if logy:
        ax.set_yscale("log")
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


class Timer:
    def __enter__(self) -> Timer:
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.seconds = time.perf_counter() - self.start
