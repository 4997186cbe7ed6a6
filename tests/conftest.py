"""Shared fixtures: float64 for reference tests.

`sc3jax.configure_cpu()` runs here, before JAX computes anything: single-threaded Eigen
makes the loop's tiny batched matrix products several times faster on CPU. It is the
only place in the suite that sets XLA_FLAGS (a user's own XLA_FLAGS entries win).

The suite also compiles with most XLA optimisations off (`jax_disable_most_optimizations`,
a JAX option, not an XLA flag): the tests' programs are small and short-running, so
compilation dominates, and it takes about a third less CPU time that way. For the same
reason it compiles fusions with XLA:CPU's legacy emitters and each program's code in one
part, where this XLA still has those flags (`COMPILE_FLAGS`).

Under xdist (`make test`: `-n 2 --dist loadfile`, a file per worker) the slowest files
start first (`SLOWEST_FIRST`), so that the two workers finish together.
"""

import os
import subprocess
import sys

#: XLA:CPU's MLIR fusion emitters take about twice as long to compile the suite's programs
#: as the legacy emitters (jaxlib 0.10.2: tests/test_apg.py in 35-41 s with this flag, 62 s
#: without, side by side on 2 cores).
LEGACY_EMITTERS = "--xla_cpu_use_fusion_emitters=false"
#: XLA:CPU splits a program's LLVM module for parallel code generation; with a test worker
#: per core there is no core to spare, and one part compiles faster (jaxlib 0.10.2,
#: `experiments/bench_compile_flags.py`, APG's distillation program: 0.89x the time with
#: both cores busy with another job).
ONE_CODEGEN_PART = "--xla_cpu_parallel_codegen_split_count=1"
#: XLA is retiring such flags, and an XLA that does not know a flag in XLA_FLAGS aborts the
#: process, so each is added only after a subprocess with it has compiled a program.
COMPILE_FLAGS = (LEGACY_EMITTERS, ONE_CODEGEN_PART)
#: Set once the probes have run, so that xdist's workers (which inherit the environment of
#: the process that probed) do not probe again.
_PROBED = "SC3JAX_TESTS_FLAGS_PROBED"
#: The files that took longest (12-60 s each on 2 cores, jaxlib 0.10.2), slowest first:
#: the workers take them before the short files, which then even out the finish. Only the
#: order of the files depends on this list.
SLOWEST_FIRST = (
    "test_apg.py",
    "test_selection.py",
    "test_tokens.py",
    "test_schemes.py",
    "test_experiments.py",
    "test_reward.py",
    "test_trainer.py",
    "test_ppo.py",
    "test_networks.py",
    "test_export.py",
    "test_residual.py",
    "test_control.py",
    "test_env.py",
    "test_sac.py",
)


def _start_flag_probes() -> dict[str, subprocess.Popen]:
    """{flag: a subprocess that compiles a program with it in XLA_FLAGS (it fails where
    XLA does not know the flag)} for each of `COMPILE_FLAGS` not set already; empty where
    the probes ran in a parent process."""
    if os.environ.get(_PROBED):
        return {}
    os.environ[_PROBED] = "1"
    flags = os.environ.get("XLA_FLAGS", "").split()
    given = {flag.split("=")[0] for flag in flags}
    return {
        flag: subprocess.Popen(
            [sys.executable, "-c", "import jax; jax.jit(lambda x: x + 1)(1.0)"],
            env={**os.environ, "XLA_FLAGS": " ".join([*flags, flag])},
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for flag in COMPILE_FLAGS
        if flag.split("=")[0] not in given
    }


# the probes run while sc3jax (and JAX) import; XLA reads XLA_FLAGS only when JAX starts
# its backend, later
_flag_probes = _start_flag_probes()

import sc3jax  # noqa: E402

sc3jax.configure_cpu()
_known = [flag for flag, probe in _flag_probes.items() if probe.wait() == 0]
os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *_known]).strip()
# the CLI's persistent compile cache stays off in tests (tests/test_cli.py turns it on in
# a temporary directory): a test run writes nothing outside its temporary directories
os.environ["SC3JAX_COMPILE_CACHE"] = "none"

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_disable_most_optimizations", True)


def pytest_configure(config):
    # xdist's loadfile hands out the files with the most tests first by default, which put
    # the slow files with one or two tests last; keep the order of the collection instead
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(items):
    """The files of `SLOWEST_FIRST` first (in its order), then the others (stable)."""
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture
def x64():
    """Run a test in float64 (reference comparisons); restores float32 afterwards."""
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)
