"""Property tests (hypothesis): random valid scenarios keep every invariant of an episode
(budget met, PSD covariances, finite costs or a reported divergence) under every causal
baseline; random single-field corruptions of a valid scenario are refused naming the field.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sc3jax.loop.scenario import make_scenario
from sc3jax.schemes import get_scheme
from sc3jax.schemes.episode import run_episode

SCHEMES = ("equal", "sensing", "communication", "greedy")


def _fields(K: int, n: int, seed: int, radius: float, noise: float, b_max: float) -> dict:
    """A valid scenario's fields: Φ of spectral radius `radius`, Γ = I (stabilisable)."""
    rng = np.random.default_rng(seed)
    Phi = rng.normal(size=(n, n))
    Phi *= radius / max(np.abs(np.linalg.eigvals(Phi)).max(), 1e-9)
    return {
        "Phi": Phi, "Gamma": np.eye(n), "V": np.eye(n) * rng.uniform(0.01, 5.0),
        "Q": np.eye(n) * 0.01, "R": np.eye(n) * 0.01, "C": rng.normal(size=(K, n)),
        "sigma_w2": np.full(K, noise), "g": 10 ** rng.uniform(-14, -10, K),
        "p": rng.uniform(0.01, 1.0, K), "N0": 3.98e-21, "T": 1e-3, "eps": 1e-5,
        "rho": 0.005, "B_max": b_max, "P1": np.eye(n), "horizon": 6,
    }  # fmt: skip


valid = st.builds(
    _fields,
    K=st.integers(1, 3),
    n=st.integers(1, 3),
    seed=st.integers(0, 2**32 - 1),
    radius=st.floats(0.2, 1.5),
    noise=st.sampled_from([0.0, 0.1, 5.0]),
    b_max=st.floats(3e3, 1e6),
)


@functools.partial(jax.jit, static_argnames="name")
def _episode(key, scenario, name):
    return run_episode(key, scenario, get_scheme(name))


@pytest.mark.slow  # one compile per (K, n) shape and scheme
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fields=valid, name=st.sampled_from(SCHEMES), seed=st.integers(0, 2**31 - 1))
def test_random_valid_scenarios_keep_every_invariant(fields, name, seed):
    s = make_scenario(**fields)
    state, info = jax.device_get(_episode(jax.random.PRNGKey(seed), s, name))
    B = np.asarray(info["bandwidth"], np.float64)
    assert np.all(B >= 0) and np.all(B.sum(-1) <= float(s.B_max) * (1 + 1e-4))
    P = np.asarray(state.P, np.float64)
    np.testing.assert_allclose(P, P.T, rtol=1e-4, atol=1e-6 * max(1.0, np.abs(P).max()))
    if np.all(np.isfinite(P)):
        assert np.linalg.eigvalsh((P + P.T) / 2).min() >= -1e-4 * max(1.0, np.abs(P).max())
    finite = np.all(np.isfinite(info["cost"])) and np.all(np.isfinite(info["expected_cost"]))
    assert finite or bool(state.diverged)  # a runaway loop is reported, never a silent NaN


#: (field, how to corrupt it): every corruption must be refused naming the field.
CORRUPTIONS = {
    "negative": lambda v: -np.abs(np.asarray(v, float)) - 1.0,
    "nan": lambda v: np.full(np.shape(v), np.nan),
    "inf": lambda v: np.full(np.shape(v), np.inf),
    "boolean": lambda v: np.full(np.shape(v), True),
    "string": lambda v: np.full(np.shape(v), "1.0").tolist(),
    "too small for float32": lambda v: np.full(np.shape(v), 1e-300),
    "too large for float32": lambda v: np.full(np.shape(v), 1e300),
    "wrong shape": lambda v: np.ones(np.shape(v) + (2,)),
}
POSITIVE = ("g", "p", "N0", "T", "B_max")


@settings(max_examples=60, deadline=None)
@given(fields=valid, field=st.sampled_from(POSITIVE + ("sigma_w2", "V", "Phi")),
       corruption=st.sampled_from(sorted(CORRUPTIONS)))  # fmt: skip
def test_random_corruptions_are_refused_naming_the_field(fields, field, corruption):
    if field in ("sigma_w2", "V", "Phi") and corruption in ("negative", "too small for float32"):
        corruption = "nan"  # valid for these fields (σ² ≥ 0, Φ any sign): corrupt otherwise
    bad = {**fields, field: CORRUPTIONS[corruption](fields[field])}
    with pytest.raises(ValueError, match=rf"^{field}\b"):
        make_scenario(**bad)
