"""XLA:CPU compile time in one code-generation part or in XLA's default parts.

    .venv/bin/python -m experiments.bench_compile_flags [--repeats 3] [--out DIR]

The test suite compiles with `--xla_cpu_parallel_codegen_split_count=1`
(tests/conftest.py): under `make test` a worker runs on each core, so XLA's parallel
code generation finds no idle core. This measures the flag's effect, side by side in
one run. Each compile runs in a fresh interpreter (XLA reads its flags once), with the
suite's settings (configure_cpu's flags, the legacy fusion emitters,
`jax_disable_most_optimizations`). The two settings alternate `--repeats` times. The
program is APG's distillation: greedy as the teacher, 2 DAgger steps of 8 environments ×
4 cycles, 3 Adam steps each. It is one of the suite's slowest to compile. It is lowered,
then compiled, and only the compile is timed.

Printed and written (bench_compile_flags.json in DIR, default runs/bench_compile_flags):
each setting's compile seconds, in run order, and the ratio of their means.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from experiments import setup
from sc3jax.configure import CPU_FLAGS

NAME = "bench_compile_flags"
#: The suite's flags (tests/conftest.py: configure_cpu's, then the legacy emitters).
_SUITE = (*CPU_FLAGS, "--xla_cpu_use_fusion_emitters=false")
SETTINGS = {"default_parts": _SUITE,
            "one_part": (*_SUITE, "--xla_cpu_parallel_codegen_split_count=1")}  # fmt: skip


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument("--repeats", type=int, default=3, help="compiles per setting")
        p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)

    args = setup.parse_args(__doc__.splitlines()[0], argv, add, name=NAME)
    if args.repeats < 1:
        setup.usage_error(NAME, f"--repeats: must be an integer >= 1, got {args.repeats}")
    return args


def _compile_seconds() -> float:
    """Seconds to compile the distillation program, in this interpreter (its XLA_FLAGS
    set whole by the parent)."""
    import jax

    from sc3jax.agents import apg
    from sc3jax.loop.scenario import paper_scenario

    jax.config.update("jax_disable_most_optimizations", True)
    scenario = paper_scenario(B_max=50e3)
    config = apg.APGConfig(total_steps=8 * 4, num_envs=8, window=4, distill_epochs=3)
    lowered = apg.distill.lower(jax.random.key(0), scenario, config, teacher="greedy",
                                updates=2)  # fmt: skip
    start = time.perf_counter()
    lowered.compile()
    return time.perf_counter() - start


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parse(argv)
    if args.child:
        print(json.dumps({"seconds": _compile_seconds()}), flush=True)
        return {}
    clock = setup.RunClock()
    out = setup.out_dir(args, NAME)
    seconds: dict[str, list[float]] = {name: [] for name in SETTINGS}
    for _ in range(args.repeats):  # alternating, so that a drift of the machine hits both
        for name, flags in SETTINGS.items():
            env = {**os.environ, "XLA_FLAGS": " ".join(flags)}
            seconds[name].append(setup.run_fresh(NAME, ["--child"], env=env)["seconds"])
    ratio = float(np.mean(seconds["one_part"]) / np.mean(seconds["default_parts"]))
    for name, values in seconds.items():
        print(f"{name}: compiles {', '.join(f'{s:.1f}' for s in values)} s")
    print(f"one part takes {ratio:.2f}x the default parts' mean compile time")
    payload = {"settings": {name: list(flags) for name, flags in SETTINGS.items()},
               "seconds": seconds, "ratio_one_part": ratio,
               "run": clock.info(False, {"repeats": args.repeats})}  # fmt: skip
    setup.write_json(setup.output_paths(out, NAME)["json"], payload)
    return payload


if __name__ == "__main__":
    main()
