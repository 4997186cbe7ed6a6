"""Shared fixtures: float64 for reference tests, the paper scenario."""

import jax
import pytest


@pytest.fixture
def x64():
    """Run a test in float64 (reference comparisons); restores float32 afterwards."""
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)
