"""Shared fixtures: float64 for reference tests.

`sc3jax.configure_cpu()` runs here, before JAX computes anything: single-threaded Eigen
makes the loop's tiny batched matrix products several times faster on CPU. It is the
only place in the suite that sets XLA_FLAGS (a user's own XLA_FLAGS entries win).

The suite also compiles with most XLA optimisations off (`jax_disable_most_optimizations`,
a JAX option, not an XLA flag): the tests' programs are small and short-running, so
compilation dominates, and it takes about a third less CPU time that way. For the same
reason it compiles fusions with XLA:CPU's legacy emitters where this XLA still has them
(`LEGACY_EMITTERS`).
"""

import os
import subprocess
import sys

import sc3jax

#: XLA:CPU's MLIR fusion emitters take about twice as long to compile the suite's programs
#: as the legacy emitters (jaxlib 0.10.2: tests/test_apg.py in 35-41 s with this flag, 62 s
#: without, side by side on 2 cores). XLA is retiring the legacy emitters, and an XLA that
#: does not know a flag in XLA_FLAGS aborts the process, so the flag is added only after a
#: subprocess with it has compiled a program.
LEGACY_EMITTERS = "--xla_cpu_use_fusion_emitters=false"
#: Set once the probe has run, so that xdist's workers (which inherit the environment of
#: the process that probed) do not probe again.
_PROBED = "SC3JAX_TESTS_EMITTERS_PROBED"


def _use_legacy_emitters_if_known() -> None:
    """Append `LEGACY_EMITTERS` to XLA_FLAGS if this XLA knows it and the user did not set
    the flag; before JAX starts its backend (XLA reads XLA_FLAGS once)."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    name = LEGACY_EMITTERS.split("=")[0]
    if os.environ.get(_PROBED) or any(flag.split("=")[0] == name for flag in flags):
        return
    os.environ[_PROBED] = "1"
    wanted = " ".join([*flags, LEGACY_EMITTERS])
    probe = subprocess.run(
        [sys.executable, "-c", "import jax; jax.jit(lambda x: x + 1)(1.0)"],
        env={**os.environ, "XLA_FLAGS": wanted},
        capture_output=True,
    )
    if probe.returncode == 0:
        os.environ["XLA_FLAGS"] = wanted


sc3jax.configure_cpu()
_use_legacy_emitters_if_known()
# the CLI's persistent compile cache stays off in tests (tests/test_cli.py turns it on in
# a temporary directory): a test run writes nothing outside its temporary directories
os.environ["SC3JAX_COMPILE_CACHE"] = "none"

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_disable_most_optimizations", True)


@pytest.fixture
def x64():
    """Run a test in float64 (reference comparisons); restores float32 afterwards."""
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)
