"""Scenario validation, JSON round trip, the paper systems and vmapping over scenarios."""

import json

import control as ct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax.loop import control, env, scenario
from sc3jax.loop.scenario import Scenario, make_scenario, paper_scenario


def _paper_fields(**override):
    """The paper scenario as plain field values (for make_scenario / from_dict)."""
    d = paper_scenario().to_dict()
    d.update(override)
    return d


# --------------------------------------------------------------------------- validation

NOT_PSD = np.diag([1.0, 1.0, 1.0, -0.5])
ASYM = scenario.V1 + np.triu(np.ones((4, 4)), 1) * 0.3


@pytest.mark.parametrize(
    "field,value",
    [
        ("B_max", -1.0),
        ("B_max", 0.0),
        ("rho", 0.0),
        ("rho", 1.5),
        ("rho", -0.1),
        ("eps", 0.0),
        ("eps", 1.0),
        ("V", NOT_PSD),
        ("P1", NOT_PSD),
        ("V", ASYM),
        ("P1", ASYM),
        ("R", np.diag([0.01, 0.01, 0.01, 0.0])),
        ("R", -0.01 * np.eye(4)),
        ("Q", np.zeros((4, 4))),
        ("C", np.eye(4)[:, :3]),
        ("C", np.ones(4)),
        ("g", np.full(3, 1e-12)),
        ("g", np.array([1e-12, 0.0, 1e-12, 1e-12])),
        ("g", np.array([1e-12, -1e-12, 1e-12, 1e-12])),
        ("p", np.array([0.1, 0.1, 0.0, 0.1])),
        ("p", np.full(5, 0.1)),
        ("sigma_w2", np.full(3, 0.1)),
        ("sigma_w2", np.array([0.1, -0.1, 0.1, 0.1])),
        ("Gamma", np.ones((3, 4))),
        ("Phi", np.ones((4, 5))),
        ("N0", -1e-21),
        ("T", 0.0),
        ("cost_threshold", 0.0),
        ("V", np.full((4, 4), np.nan)),
        ("B_max", "fast"),
        ("Phi", [[1.0, 2.0], [3.0]]),
        ("P1", np.eye(4)[None]),
        ("signal_variance", "raw"),
        ("signal_variance", None),
        ("horizon", 0),
        ("horizon", -5),
        ("horizon", 40.5),
        ("horizon", "40"),
        ("horizon", True),
        ("unstable_steps", 0),
        # booleans and numeric strings are not numbers
        ("B_max", True),
        ("B_max", "50000"),
        ("g", [1e-12, "1e-12", 1e-12, 1e-12]),
        ("p", np.array([True, True, True, True])),
        ("Phi", np.full((4, 4), "0.5")),
        # values the float32 computation cannot hold
        ("B_max", 1e-300),
        ("N0", 1e-60),
        ("cost_threshold", 1e39),
        ("g", [1e-12, 1e-12, 1e-50, 1e-12]),
        ("horizon", 10**12),
    ],
)
def test_invalid_field_raises_naming_it(field, value):
    with pytest.raises(ValueError, match=rf"^{field}\b"):
        paper_scenario(**{field: value})


def test_representable_in_float64_is_accepted_there(x64):
    s = paper_scenario(N0=1e-60, dtype=jnp.float64)
    assert float(s.N0) == 1e-60


def test_non_stabilisable_raises():
    fields = dict(
        Phi=np.diag([2.0, 0.5]), Gamma=np.array([[0.0], [1.0]]), V=np.eye(2), Q=np.eye(2),
        R=np.eye(1), C=np.eye(2), sigma_w2=np.full(2, 0.1), g=np.full(2, 1e-12),
        p=np.full(2, 0.1), N0=4e-21, T=1e-3, eps=1e-5, rho=0.005, B_max=5e4, P1=np.eye(2),
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"Phi, Gamma.*stabilisable"):
        make_scenario(**fields)
    # the uncontrollable mode made stable: fine
    s = make_scenario(**{**fields, "Phi": np.diag([0.9, 2.0])})
    assert np.abs(np.linalg.eigvals(np.asarray(s.Phi - s.Gamma @ s.G))).max() < 1
    # an unstable but controllable mode: fine
    make_scenario(**{**fields, "Phi": np.array([[2.0, 1.0], [0.0, 0.5]])})


def test_unknown_system_raises():
    with pytest.raises(ValueError, match="system"):
        paper_scenario(system="nope")


def test_unknown_and_missing_keys_in_dict_and_json(tmp_path):
    good = _paper_fields()
    with pytest.raises(ValueError, match="unknown.*'foo'"):
        Scenario.from_dict({**good, "foo": 1})
    for key in ("B_max", "Phi", "horizon", "signal_variance"):
        d = dict(good)
        del d[key]
        with pytest.raises(ValueError, match=rf"missing.*'{key}'"):
            Scenario.from_dict(d)
    path = tmp_path / "s.json"
    path.write_text(json.dumps({**good, "Bmax": 5e4}))
    with pytest.raises(ValueError, match="unknown.*'Bmax'"):
        Scenario.from_json(path)
    d = dict(good)
    del d["rho"]
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"missing.*'rho'"):
        Scenario.from_json(path)
    # invalid values from a file name the field too
    path.write_text(json.dumps({**good, "eps": 2.0}))
    with pytest.raises(ValueError, match="^eps"):
        Scenario.from_json(path)
    with pytest.raises(ValueError, match="unknown.*'bar'"):
        make_scenario(**good, bar=3)


@pytest.mark.parametrize("text", ["{", "", "not json", '{"Phi": [1, 2,]}', "[1, 2]", "42"])
def test_malformed_json_raises(tmp_path, text):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(ValueError, match="scenario"):
        Scenario.from_json(path)


# --------------------------------------------------------------------------- round trip


def _assert_bit_equal(a: Scenario, b: Scenario):
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb  # includes the static fields
    for x, y in zip(la, lb, strict=True):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("system", scenario.SYSTEMS)
def test_json_round_trip_exact_float64(x64, tmp_path, system):
    s = paper_scenario(scenario_seed=3, system=system, B_max=42e3, signal_variance="second_moment")
    assert s.Phi.dtype == jnp.float64
    path = tmp_path / "s.json"
    s.to_json(path)
    s2 = Scenario.from_json(path)
    _assert_bit_equal(s, s2)
    assert s2.to_dict() == s.to_dict()
    assert json.loads(path.read_text()) == s.to_dict()
    assert set(s.to_dict()) == set(scenario.JSON_KEYS)


def test_json_round_trip_exact_float32(tmp_path):
    s = paper_scenario(scenario_seed=1, horizon=17, unstable_steps=5, cost_threshold=55.5)
    assert s.Phi.dtype == jnp.float32
    path = tmp_path / "s.json"
    s.to_json(path)
    s2 = Scenario.from_json(path)
    _assert_bit_equal(s, s2)
    assert s2.to_dict() == s.to_dict()
    assert (s2.horizon, s2.unstable_steps, s2.signal_variance) == (17, 5, "innovation")


def test_scenario_seed_changes_geometry_and_p1_only():
    a, b = paper_scenario(scenario_seed=0), paper_scenario(scenario_seed=1)
    assert not np.array_equal(a.g, b.g)
    assert not np.array_equal(a.P1, b.P1)
    np.testing.assert_array_equal(a.Phi, b.Phi)
    c = paper_scenario(scenario_seed=0)
    _assert_bit_equal(a, c)


# --------------------------------------------------------------------------- systems


@pytest.mark.parametrize("system", scenario.SYSTEMS)
def test_systems_build_and_derive_lqr(x64, system):
    s = paper_scenario(system=system)
    n = 10 if system == "k10" else 4
    assert s.num_states == s.num_inputs == s.num_sensors == n
    assert s.g.shape == s.p.shape == s.sigma_w2.shape == (n,)
    Phi, Gamma, Q, R = (np.asarray(getattr(s, k)) for k in ("Phi", "Gamma", "Q", "R"))
    G_ref, S_ref, _ = ct.dlqr(Phi, Gamma, Q, R)
    np.testing.assert_allclose(s.S, S_ref, rtol=1e-8, atol=1e-10 * np.abs(S_ref).max())
    np.testing.assert_allclose(s.G, G_ref, rtol=1e-8, atol=1e-10 * np.abs(G_ref).max())
    G, S, M = control.lqr(s.Phi, s.Gamma, s.Q, s.R)
    np.testing.assert_allclose(s.G, G, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(s.S, S, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(s.M, M, rtol=1e-10, atol=1e-14)
    M_ref = G_ref.T @ (R + Gamma.T @ S_ref @ Gamma) @ G_ref
    np.testing.assert_allclose(s.M, M_ref, rtol=1e-8, atol=1e-10 * np.abs(M_ref).max())
    # paper defaults
    np.testing.assert_array_equal(s.Q, 0.01 * np.eye(n))
    np.testing.assert_array_equal(s.C, np.eye(n))
    assert float(s.B_max) == 50e3 and float(s.rho) == 0.005 and float(s.T) == 1e-3
    assert float(s.N0) == pytest.approx(10 ** (-17.4) * 1e-3, rel=1e-12)
    assert np.all(np.linalg.eigvalsh(np.asarray(s.P1)) > 0)


def test_paper_system_matrices():
    s = paper_scenario()
    np.testing.assert_allclose(s.Phi, scenario.PHI1, rtol=1e-7)
    np.testing.assert_allclose(s.Gamma, scenario.GAMMA1, rtol=1e-7)
    np.testing.assert_allclose(s.V, scenario.V1, rtol=1e-7)
    np.testing.assert_allclose(paper_scenario(system="phi2").Phi, np.diag([1.5] * 4))
    d = paper_scenario(system="decoupled")
    np.testing.assert_array_equal(d.Gamma, np.eye(4))
    np.testing.assert_array_equal(d.V, np.eye(4))
    assert np.count_nonzero(np.asarray(d.Phi) - np.diag(np.diag(np.asarray(d.Phi)))) == 0


def test_k10_spectral_radius(x64):
    s = paper_scenario(system="k10")
    assert s.num_states == s.num_sensors == 10
    rho = np.abs(np.linalg.eigvals(np.asarray(s.Phi))).max()
    assert rho == pytest.approx(scenario.K10_SPECTRAL_RADIUS, rel=1e-10)
    assert rho == pytest.approx(1.1, rel=1e-10)
    np.testing.assert_array_equal(s.Gamma, np.eye(10))
    np.testing.assert_array_equal(s.C, np.eye(10))


def test_replace_system_rederives(x64):
    s = paper_scenario()
    s2 = s.replace_system(Phi=jnp.asarray(scenario.PHI3))
    G_ref, S_ref, _ = ct.dlqr(scenario.PHI3, scenario.GAMMA1, 0.01 * np.eye(4), 0.01 * np.eye(4))
    np.testing.assert_allclose(s2.S, S_ref, rtol=1e-8)
    np.testing.assert_allclose(s2.G, G_ref, rtol=1e-8)
    assert not np.allclose(s2.G, s.G)
    # equal to building from scratch with that Phi
    s3 = paper_scenario(Phi=scenario.PHI3)
    np.testing.assert_allclose(s2.S, s3.S, rtol=1e-12)
    np.testing.assert_allclose(s2.M, s3.M, rtol=1e-12)
    # jittable: a Φ_11 sweep as in the decoupled-system figure
    d = paper_scenario(system="decoupled")
    phi11 = jnp.asarray([0.5, 1.0, 1.5, 2.0])
    Gs = jax.jit(jax.vmap(lambda a: d.replace_system(Phi=d.Phi.at[0, 0].set(a)).G))(phi11)
    for i, a in enumerate(np.asarray(phi11)):
        Phi = np.diag([a, 1.5, 1.5, 1.5])
        G_ref = ct.dlqr(Phi, np.eye(4), 0.01 * np.eye(4), 0.01 * np.eye(4))[0]
        np.testing.assert_allclose(Gs[i], G_ref, rtol=1e-8, atol=1e-12)
    # R changed: re-derived as well
    s4 = s.replace_system(R=jnp.eye(4))
    G_ref = ct.dlqr(scenario.PHI1, scenario.GAMMA1, 0.01 * np.eye(4), np.eye(4))[0]
    np.testing.assert_allclose(s4.G, G_ref, rtol=1e-8)


def test_overrides_apply():
    s = paper_scenario(B_max=40e3, p=np.full(4, 0.5), sigma_w2=np.full(4, 0.2))
    assert float(s.B_max) == 40e3
    np.testing.assert_allclose(s.p, 0.5)
    np.testing.assert_allclose(s.sigma_w2, 0.2)
    assert scenario.dbm_per_hz_to_w(-174) == pytest.approx(10 ** (-17.4) * 1e-3)
    assert scenario.dbw_to_w(-10) == pytest.approx(0.1)


# --------------------------------------------------------------------------- stack / vmap


def test_stack_and_vmap():
    scens = [paper_scenario(scenario_seed=i, B_max=b) for i, b in enumerate((30e3, 50e3, 100e3))]
    st = scenario.stack(scens)
    assert st.Phi.shape == (3, 4, 4) and st.B_max.shape == (3,)
    assert st.horizon == 40
    # vmap the Riccati derivation over scenarios
    G, S, M = jax.jit(jax.vmap(lambda s: control.lqr(s.Phi, s.Gamma, s.Q, s.R)))(st)
    for i, s in enumerate(scens):
        np.testing.assert_allclose(G[i], s.G, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(S[i], s.S, rtol=1e-5, atol=1e-6)
    # vmap an environment step over scenarios (and keys)
    keys = jax.random.split(jax.random.key(0), 3)

    def run(key, s):
        k0, k1 = jax.random.split(key)
        state, _ = env.reset(k0, s)
        B = jnp.full(s.num_sensors, s.B_max / s.num_sensors)
        _, _, r, _, info = env.step_bandwidth(k1, state, B, s)
        return r, info["bandwidth"], info["throughput"]

    r, B, D = jax.jit(jax.vmap(run))(keys, st)
    assert r.shape == (3,)
    np.testing.assert_allclose(np.asarray(B).sum(-1), [30e3, 50e3, 100e3], rtol=1e-6)
    run_one = jax.jit(run)  # one scenario at a time (one compilation: scenarios are traced)
    for i, s in enumerate(scens):
        r_i, B_i, D_i = run_one(keys[i], s)
        np.testing.assert_allclose(r[i], r_i, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(D[i], D_i, rtol=1e-4, atol=1e-3)


def test_stack_rejects_mixed_static_fields():
    with pytest.raises(ValueError, match="stack"):
        scenario.stack([paper_scenario(), paper_scenario(horizon=10)])


def test_num_sensors_and_num_states_size_the_built_in_systems():
    base = paper_scenario()
    many = paper_scenario(num_sensors=10)
    assert many.num_sensors == 10 and many.num_states == 4
    np.testing.assert_array_equal(np.asarray(many.C), np.eye(4)[np.arange(10) % 4])
    assert many.g.shape == many.p.shape == many.sigma_w2.shape == (10,)
    # num_sensors = n (and num_states = 10 for k10) reproduce the default draws
    np.testing.assert_array_equal(np.asarray(paper_scenario(num_sensors=4).g), base.g)
    square = paper_scenario(system="k10", num_states=20)
    assert square.num_sensors == square.num_states == 20
    rho = np.abs(np.linalg.eigvals(np.asarray(square.Phi, np.float64))).max()
    np.testing.assert_allclose(rho, scenario.K10_SPECTRAL_RADIUS, rtol=1e-5)
    np.testing.assert_array_equal(
        np.asarray(paper_scenario(system="k10", num_states=10).Phi),
        np.asarray(paper_scenario(system="k10").Phi),
    )
    for bad in ({"num_sensors": 0}, {"num_sensors": True}, {"num_sensors": 2.0},
                {"num_states": 6}):  # fmt: skip
        with pytest.raises(ValueError, match=rf"^{next(iter(bad))}"):
            paper_scenario(**bad)
