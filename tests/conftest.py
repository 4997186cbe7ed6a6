"""Shared fixtures: float64 for reference tests.

`sc3jax.configure_cpu()` runs here, before JAX computes anything: single-threaded Eigen
makes the loop's tiny batched matrix products several times faster on CPU. It is the
only place in the suite that sets XLA_FLAGS (a user's own XLA_FLAGS entries win).

The suite also compiles with most XLA optimisations off (`jax_disable_most_optimizations`,
a JAX option, not an XLA flag): the tests' programs are small and short-running, so
compilation dominates, and it takes about a third less CPU time that way.
"""

import os

import sc3jax

sc3jax.configure_cpu()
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
