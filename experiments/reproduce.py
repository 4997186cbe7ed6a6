"""Run every figure script of model §5 in one Python process (compiled programs are shared
between scripts with the same shapes; in quick mode that is nearly all of them).

    python -m experiments.reproduce [--quick] [--root DIR] [--only NAME ...]

Each figure goes to DIR/<name> (DIR: runs, or runs/quick with --quick). cost_vs_bmax
runs before state_input_cost and throughput, which read its sweep. The scheduling and
algorithm-comparison figures (experiments/scheduling.py, experiments/algorithms.py) run
too when present. A failing figure is reported and the others still run; the exit
status is 1 if any failed.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
import traceback
from collections.abc import Sequence

from experiments import setup

FIGURES = ("convergence", "cost_vs_bmax", "state_input_cost", "throughput", "cost_vs_T",
           "cost_vs_power", "cost_vs_noise", "k10", "allocation_vs_gain",
           "allocation_vs_phi")  # fmt: skip
#: Figure scripts of other parts of the project, run when present.
OTHER_FIGURES = ("scheduling", "algorithms")


def main(argv: Sequence[str] | None = None) -> int:
    setup.configure_cpu()  # before the first figure computes (each figure's main repeats it)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny budgets (smoke run)")
    p.add_argument("--root", default=None, help="output root (default runs or runs/quick)")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME", help="these figures")
    args = p.parse_args(None if argv is None else list(argv))
    root = args.root or ("runs/quick" if args.quick else "runs")
    names = list(args.only or (*FIGURES, *OTHER_FIGURES))
    failed, times = [], {}
    for name in names:
        try:
            module = importlib.import_module(f"experiments.{name}")
        except ImportError:
            if name in OTHER_FIGURES:
                print(f"== {name}: not present, skipped", flush=True)
                continue
            raise
        print(f"== {name}{' (quick)' if args.quick else ''}", flush=True)
        start = time.perf_counter()
        try:
            module.main([*(["--quick"] if args.quick else []), "--out", f"{root}/{name}"])
        except Exception:  # noqa: BLE001 - report and go on with the other figures
            traceback.print_exc()
            failed.append(name)
        times[name] = time.perf_counter() - start
    print("== wall time per figure: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()))
    if failed:
        print(f"== FAILED: {' '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
