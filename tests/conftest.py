"""Shared fixtures: float64 for reference tests.

`sc3jax.configure_cpu()` runs here, before JAX computes anything: single-threaded Eigen
makes the loop's tiny batched matrix products several times faster on CPU. It is the
only place in the suite that sets XLA_FLAGS (a user's own XLA_FLAGS entries win).

The suite also compiles with most XLA optimisations off (`jax_disable_most_optimizations`,
a JAX option, not an XLA flag): the tests' programs are small and short-running, so
compilation dominates, and it takes about a third less CPU time that way. For the same
reason it compiles fusions with XLA:CPU's legacy emitters where this XLA still has them
(`LEGACY_EMITTERS`).

Under xdist (`make test`: `-n 2 --dist loadfile`, a file per worker) the slowest files
start first (`SLOWEST_FIRST`), so that the two workers finish together.
"""

import os
import subprocess
import sys

#: XLA:CPU's MLIR fusion emitters take about twice as long to compile the suite's programs
#: as the legacy emitters (jaxlib 0.10.2: tests/test_apg.py in 35-41 s with this flag, 62 s
#: without, side by side on 2 cores). XLA is retiring the legacy emitters, and an XLA that
#: does not know a flag in XLA_FLAGS aborts the process, so the flag is added only after a
#: subprocess with it has compiled a program.
LEGACY_EMITTERS = "--xla_cpu_use_fusion_emitters=false"
#: Set once the probe has run, so that xdist's workers (which inherit the environment of
#: the process that probed) do not probe again.
_PROBED = "SC3JAX_TESTS_EMITTERS_PROBED"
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


def _start_emitter_probe() -> subprocess.Popen | None:
    """A subprocess that compiles a program with `LEGACY_EMITTERS` in XLA_FLAGS (it fails
    where XLA does not know the flag); None where the flag is set already or the probe ran
    in a parent process."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    name = LEGACY_EMITTERS.split("=")[0]
    if os.environ.get(_PROBED) or any(flag.split("=")[0] == name for flag in flags):
        return None
    os.environ[_PROBED] = "1"
    return subprocess.Popen(
        [sys.executable, "-c", "import jax; jax.jit(lambda x: x + 1)(1.0)"],
        env={**os.environ, "XLA_FLAGS": " ".join([*flags, LEGACY_EMITTERS])},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


# the probe runs while sc3jax (and JAX) import; XLA reads XLA_FLAGS only when JAX starts
# its backend, later
_emitter_probe = _start_emitter_probe()

import sc3jax  # noqa: E402

sc3jax.configure_cpu()
if _emitter_probe is not None and _emitter_probe.wait() == 0:
    os.environ["XLA_FLAGS"] = f"{os.environ['XLA_FLAGS']} {LEGACY_EMITTERS}"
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
