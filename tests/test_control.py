"""LQR / DARE and Kalman filter (sc3jax.loop.control) against independent references.

References: python-control's `dlqr` for the Riccati solution and gain, float64
NumPy implementations of the textbook Kalman formulas, finite differences for
gradients.
"""

import control as ct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax.loop import control, scenario


def _rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


def _random_stabilisable(seed=3, n=5, m=3):
    """A random unstable (generically controllable) system with random PD weights."""
    rng = np.random.default_rng(seed)
    Phi = rng.standard_normal((n, n))
    Gamma = rng.standard_normal((n, m))
    Hq = rng.standard_normal((n, n))
    Hr = rng.standard_normal((m, m))
    Q = Hq.T @ Hq + 0.1 * np.eye(n)
    R = Hr.T @ Hr + 0.1 * np.eye(m)
    assert np.abs(np.linalg.eigvals(Phi)).max() > 1  # the test should exercise an unstable Phi
    assert np.linalg.matrix_rank(ct.ctrb(Phi, Gamma)) == n
    return Phi, Gamma, Q, R


def _systems():
    q = 0.01 * np.eye(4)
    return {
        "paper": (scenario.PHI1, scenario.GAMMA1, q, q),
        "phi2": (scenario.PHI2, scenario.GAMMA1, q, q),
        "phi3": (scenario.PHI3, scenario.GAMMA1, q, q),
        "random5x3": _random_stabilisable(),
    }


SYSTEMS = _systems()

# The functions under test, jitted: op by op, each call is tens of small compilations.
_lqr = jax.jit(control.lqr)
_dare = jax.jit(control.dare)
_dare_residual = jax.jit(control.dare_residual)
_kalman_gain = jax.jit(control.kalman_gain)
_kalman_gain_whitened = jax.jit(control.kalman_gain_whitened)
_kalman_update = jax.jit(control.kalman_update)
_kalman_predict = jax.jit(control.kalman_predict)
_joseph = jax.jit(control._joseph)
_posterior_covariance = jax.jit(control.posterior_covariance)
_psd_factor = jax.jit(control.psd_factor)


# --------------------------------------------------------------------------- LQR / DARE


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_lqr_matches_python_control(x64, name):
    Phi, Gamma, Q, R = SYSTEMS[name]
    G_ref, S_ref, _ = ct.dlqr(Phi, Gamma, Q, R)
    args = [jnp.asarray(a, jnp.float64) for a in (Phi, Gamma, Q, R)]
    G, S, M = _lqr(*args)
    assert S.dtype == jnp.float64
    assert _rel_err(S, S_ref) <= 1e-8
    assert _rel_err(G, G_ref) <= 1e-8
    S_dare = _dare(*args)
    assert _rel_err(S_dare, S_ref) <= 1e-8
    # M = G^T (R + Γ^T S Γ) G from the reference quantities
    M_ref = G_ref.T @ (R + Gamma.T @ S_ref @ Gamma) @ G_ref
    assert _rel_err(M, M_ref) <= 1e-8
    # the closed loop is stable
    assert np.abs(np.linalg.eigvals(Phi - Gamma @ np.asarray(G))).max() < 1
    # Riccati residual: relative to max|S|
    assert float(_dare_residual(S, *args)) < 1e-12


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_lqr_float32_close_to_python_control(name):
    """The production dtype: float32 should still be accurate to a few 1e-5."""
    Phi, Gamma, Q, R = SYSTEMS[name]
    G_ref, S_ref, _ = ct.dlqr(Phi, Gamma, Q, R)
    G, S, _ = _lqr(*[jnp.asarray(a, jnp.float32) for a in (Phi, Gamma, Q, R)])
    assert S.dtype == jnp.float32
    assert _rel_err(S, S_ref) < 1e-4
    assert _rel_err(G, G_ref) < 1e-4


def test_dare_residual_detects_wrong_solution(x64):
    """dare_residual is a real check: it is large for a wrong S."""
    Phi, Gamma, Q, R = (jnp.asarray(a) for a in SYSTEMS["paper"])
    S = _dare(Phi, Gamma, Q, R)
    assert float(_dare_residual(S, Phi, Gamma, Q, R)) < 1e-12
    assert float(_dare_residual(1.01 * S, Phi, Gamma, Q, R)) > 1e-3


def test_lqr_vmap_matches_loop(x64):
    rng = np.random.default_rng(7)
    q = 0.01 * np.eye(4)
    Phis = [scenario.PHI1, scenario.PHI2, scenario.PHI3, rng.standard_normal((4, 4))]
    Gammas = [scenario.GAMMA1, scenario.GAMMA1, np.eye(4), rng.standard_normal((4, 4))]
    Qs = [q, q, np.eye(4), q]
    Rs = [q, 2 * q, np.eye(4), q]
    batch = [jnp.asarray(np.stack(a)) for a in (Phis, Gammas, Qs, Rs)]
    Gb, Sb, Mb = jax.jit(jax.vmap(control.lqr))(*batch)
    for i in range(4):
        G, S, M = _lqr(*(jnp.asarray(a[i]) for a in (Phis, Gammas, Qs, Rs)))
        np.testing.assert_allclose(Gb[i], G, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(Sb[i], S, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(Mb[i], M, rtol=1e-10, atol=1e-14)
        G_ref, S_ref, _ = ct.dlqr(Phis[i], Gammas[i], Qs[i], Rs[i])
        assert _rel_err(Sb[i], S_ref) <= 1e-8
        assert _rel_err(Gb[i], G_ref) <= 1e-8


def test_dare_gradient_matches_finite_difference(x64):
    Phi0, Gamma, Q, R = (jnp.asarray(a) for a in SYSTEMS["paper"])

    def f(Phi):
        return jnp.trace(control.dare(Phi, Gamma, Q, R))

    grad = np.asarray(jax.jit(jax.grad(f))(Phi0))
    assert np.all(np.isfinite(grad))
    f_jit = jax.jit(f)
    h = 1e-6
    fd = np.zeros((4, 4))
    for i in range(4):
        for j in range(4):
            E = jnp.zeros((4, 4)).at[i, j].set(h)
            fd[i, j] = (float(f_jit(Phi0 + E)) - float(f_jit(Phi0 - E))) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())
    # also against python-control's DARE, differentiated numerically
    fd_ct = np.zeros((4, 4))
    P0 = np.asarray(Phi0)
    for i in range(4):
        for j in range(4):
            E = np.zeros((4, 4))
            E[i, j] = h
            Sp = ct.dare(P0 + E, np.asarray(Gamma), np.asarray(Q), np.asarray(R))[0]
            Sm = ct.dare(P0 - E, np.asarray(Gamma), np.asarray(Q), np.asarray(R))[0]
            fd_ct[i, j] = (np.trace(Sp) - np.trace(Sm)) / (2 * h)
    np.testing.assert_allclose(grad, fd_ct, rtol=1e-5, atol=1e-7 * np.abs(fd_ct).max())


# --------------------------------------------------------------------------- Kalman


def _ref_update(xhat, P, C, W, y):
    """Textbook Kalman measurement update in float64 NumPy."""
    S = C @ P @ C.T + W
    K = P @ C.T @ np.linalg.inv(S)
    x_post = xhat + K @ (y - C @ xhat)
    P_post = (np.eye(P.shape[0]) - K @ C) @ P
    return K, x_post, P_post


def _random_problem(rng, n, K):
    H = rng.standard_normal((n, n))
    P = H.T @ H + 0.1 * np.eye(n)
    C = rng.standard_normal((K, n))
    xhat = rng.standard_normal(n)
    y = rng.standard_normal(K) * 3
    pi = rng.uniform(0.2, 5.0, size=K)
    return xhat, P, C, pi, y


@pytest.mark.parametrize("n,K", [(4, 4), (5, 3), (3, 6), (10, 10), (4, 9)])  # K > 6: loop
def test_kalman_update_matches_textbook(x64, n, K):
    rng = np.random.default_rng(n * 10 + K)
    xhat, P, C, pi, y = _random_problem(rng, n, K)
    W = np.diag(1 / pi)
    K_ref, x_ref, P_ref = _ref_update(xhat, P, C, W, y)
    Kg = _kalman_gain(jnp.asarray(P), jnp.asarray(C), jnp.asarray(pi))
    np.testing.assert_allclose(Kg, K_ref, rtol=1e-10, atol=1e-12)
    innovation_w = np.sqrt(pi) * (y - C @ xhat)
    x_post, P_post = _kalman_update(*(jnp.asarray(a) for a in (xhat, P, C, pi, innovation_w)))
    np.testing.assert_allclose(x_post, x_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P_post, P_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(P_post, np.asarray(P_post).T)


def test_the_gain_calls_no_lapack():
    """At every K the gain is `control.solve`'s elimination (unrolled up to
    MAX_UNROLLED_SENSORS, a loop above), not LAPACK's batched Cholesky and triangular
    solve: those cost more under vmap and deadlock on jax 0.10 when two devices run them
    at once (a K = 10 APG training on 2 devices hung in `lapack_strsm_ffi`)."""
    rng = np.random.default_rng(0)

    def hlo(K, gain=control.kalman_gain_whitened):
        _, P, C, pi, _ = _random_problem(rng, 10, K)
        batched = jax.vmap(gain, in_axes=(None, None, 0))
        return jax.jit(batched).lower(P, C, np.tile(pi, (64, 1))).as_text().lower()

    for K in (2, control.MAX_UNROLLED_SENSORS, control.MAX_UNROLLED_SENSORS + 1):
        assert "lapack" not in hlo(K)

    def cholesky_gain(P, C, pi):  # the check can fail: LAPACK shows in the HLO text
        Z = C @ P @ C.T * pi[:, None] + jnp.eye(C.shape[0])
        return jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(Z), True), C @ P)

    assert "lapack" in hlo(4, cholesky_gain)


def test_kalman_update_float32_close_to_reference():
    rng = np.random.default_rng(11)
    xhat, P, C, pi, y = _random_problem(rng, 4, 4)
    _, x_ref, P_ref = _ref_update(xhat, P, C, np.diag(1 / pi), y)
    x_post, P_post = _kalman_update(
        *(jnp.asarray(a, jnp.float32) for a in (xhat, P, C, pi, np.sqrt(pi) * (y - C @ xhat)))
    )
    assert x_post.dtype == jnp.float32
    np.testing.assert_allclose(x_post, x_ref, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(P_post, P_ref, rtol=1e-4, atol=1e-4 * np.abs(P_ref).max())


def test_kalman_predict_matches_reference(x64):
    rng = np.random.default_rng(5)
    n, m = 4, 4
    x = rng.standard_normal(n)
    H = rng.standard_normal((n, n))
    P = H @ H.T
    u = rng.standard_normal(m)
    Phi, Gamma, V = scenario.PHI1, scenario.GAMMA1, scenario.V1
    xp, Pp = _kalman_predict(*(jnp.asarray(a) for a in (x, P, u, Phi, Gamma, V)))
    np.testing.assert_allclose(xp, Phi @ x + Gamma @ u, rtol=1e-12)
    np.testing.assert_allclose(Pp, Phi @ P @ Phi.T + V, rtol=1e-12)


@pytest.mark.parametrize("k", [0, 2])
def test_zero_precision_gives_zero_gain(x64, k):
    rng = np.random.default_rng(21 + k)
    n, K = 4, 4
    xhat, P, C, pi, y = _random_problem(rng, n, K)
    pi[k] = 0.0
    Kg = np.asarray(_kalman_gain(jnp.asarray(P), jnp.asarray(C), jnp.asarray(pi)))
    assert np.all(Kg[:, k] == 0.0)
    assert np.all(np.isfinite(Kg))
    # reference: the same update without sensor k
    keep = np.arange(K) != k
    K_ref, x_ref, P_ref = _ref_update(xhat, P, C[keep], np.diag(1 / pi[keep]), y[keep])
    np.testing.assert_allclose(Kg[:, keep], K_ref, rtol=1e-10, atol=1e-12)
    innovation_w = np.sqrt(pi) * (y - C @ xhat)
    x_post, P_post = _kalman_update(*(jnp.asarray(a) for a in (xhat, P, C, pi, innovation_w)))
    np.testing.assert_allclose(x_post, x_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P_post, P_ref, rtol=1e-10, atol=1e-12)
    # whatever arrives in the silent sensor's innovation slot is ignored exactly
    junk = innovation_w.copy()
    junk[k] = 1e30
    x_junk, P_junk = _kalman_update(*(jnp.asarray(a) for a in (xhat, P, C, pi, junk)))
    np.testing.assert_array_equal(x_junk, x_post)
    np.testing.assert_array_equal(P_junk, P_post)


def test_all_sensors_silent_leaves_prior_unchanged():
    rng = np.random.default_rng(2)
    xhat, P, C, _, _ = _random_problem(rng, 4, 4)
    pi = np.zeros(4)
    args = [jnp.asarray(a, jnp.float32) for a in (xhat, P, C, pi, rng.standard_normal(4))]
    x_post, P_post = _kalman_update(*args)
    np.testing.assert_array_equal(x_post, args[0])
    np.testing.assert_allclose(P_post, args[1], rtol=1e-6)


@pytest.mark.parametrize("K", [4, 12])  # 12 > n: the information form
@pytest.mark.parametrize("random_C", [False, True])
def test_covariance_stays_psd_float32_unstable_system(random_C, K):
    """1000 float32 update/predict cycles of Φ2 = 1.5 I with precisions 0, O(1), 1e8."""
    n = 4
    Phi = jnp.asarray(scenario.PHI2, jnp.float32)
    Gamma = jnp.asarray(scenario.GAMMA1, jnp.float32)
    V = jnp.asarray(scenario.V1, jnp.float32)
    rng = np.random.default_rng(1 if random_C else 0)
    C_fixed = np.eye(n)[np.arange(K) % n]  # sensor k reads state k mod n
    C = jnp.asarray(rng.standard_normal((K, n)) if random_C else C_fixed, jnp.float32)
    steps = 1000
    kind = rng.choice(3, size=(steps, K), p=[0.3, 0.4, 0.3])
    pi = np.where(kind == 0, 0.0, np.where(kind == 1, rng.lognormal(0, 2, (steps, K)), 1e8))
    pi = jnp.asarray(pi, jnp.float32)
    innov = jnp.asarray(rng.standard_normal((steps, K)), jnp.float32)
    G = _lqr(Phi, Gamma, 0.01 * jnp.eye(n), 0.01 * jnp.eye(n))[0]

    def cycle(carry, inp):
        xhat, P = carry
        pi_t, z = inp
        x_post, P_post = control.kalman_update(xhat, P, C, pi_t, z)
        u = -G @ x_post
        xhat_next, P_next = control.kalman_predict(x_post, P_post, u, Phi, Gamma, V)
        return (xhat_next, P_next), (P_post, P_next)

    P0 = jnp.eye(n, dtype=jnp.float32)
    _, (P_posts, P_priors) = jax.jit(lambda: jax.lax.scan(cycle, (jnp.zeros(n), P0), (pi, innov)))()
    for Ps in (P_posts, P_priors):
        Ps = np.asarray(Ps)
        assert Ps.dtype == np.float32
        assert np.all(np.isfinite(Ps))
        np.testing.assert_array_equal(Ps, np.swapaxes(Ps, -1, -2))
        eig = np.linalg.eigvalsh(Ps.astype(np.float64))
        scale = np.abs(Ps).max(axis=(-1, -2))
        assert np.all(eig.min(axis=-1) >= -1e-5 * scale)
    # the prior always contains V (PSD posterior + V): its smallest eigenvalue is ≥ λmin(V)
    eig_prior = np.linalg.eigvalsh(np.asarray(P_priors, np.float64)).min(axis=-1)
    assert np.all(eig_prior >= np.linalg.eigvalsh(scenario.V1).min() * (1 - 1e-3))


@pytest.mark.parametrize("K", [5, 40])
def test_information_form_equals_the_innovation_form(x64, K):
    """Above n sensors the filter's n×n information form gives the K×K innovation form's
    P_t, gain and x̂_t (float64), silent sensors included, on a singular prior too."""
    rng = np.random.default_rng(K)
    xhat, P, C, pi, y = _random_problem(rng, 4, K)
    pi[::3] = 0.0
    assert control.use_information_form(jnp.asarray(C))
    H = rng.standard_normal((2, 4))
    for prior in (P, H.T @ H):  # full rank, rank 2
        innovation_w = np.sqrt(pi) * (y - C @ xhat)
        args = [jnp.asarray(a) for a in (xhat, prior, C, pi, innovation_w)]
        x_post, P_post = _kalman_update(*args)
        Kw, Cw = _kalman_gain_whitened(*args[1:4])
        P_ref = _joseph(args[1], Kw, Cw)
        scale = np.abs(prior).max()
        np.testing.assert_allclose(P_post, P_ref, atol=1e-11 * scale)
        np.testing.assert_allclose(x_post, xhat + Kw @ innovation_w, atol=1e-10)
        np.testing.assert_allclose(_posterior_covariance(*args[1:4]), P_post)


@pytest.mark.parametrize("rank", [4, 2, 0])
def test_psd_factor_reproduces_a_psd_matrix_of_any_rank(x64, rank):
    """L Lᵀ = A for a PSD A of full, low and zero rank (float64); L is lower triangular
    and the program calls no LAPACK (it runs where batched LAPACK deadlocks)."""
    rng = np.random.default_rng(rank)
    H = rng.normal(size=(rank, 4))
    A = jnp.asarray(H.T @ H)
    L = np.asarray(_psd_factor(A))
    np.testing.assert_allclose(L @ L.T, A, atol=1e-12 * max(1.0, float(np.abs(A).max())))
    np.testing.assert_array_equal(L, np.tril(L))
    hlo = jax.jit(jax.vmap(control.psd_factor)).lower(jnp.tile(A, (8, 1, 1))).as_text()
    assert "lapack" not in hlo.lower()
