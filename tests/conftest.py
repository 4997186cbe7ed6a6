"""Shared fixtures: float64 for reference tests, the paper scenario."""

import os

# Before JAX starts: tiny batched matrix products run several times faster without
# Eigen's multi-threading on CPU (see sc3jax.ppo); set here so the suite stays fast.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def x64():
    """Run a test in float64 (reference comparisons); restores float32 afterwards."""
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)
