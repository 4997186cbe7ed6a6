"""LQR control and Kalman filtering of the SC3 loop (paper §III-A).

All functions are pure and jittable, and work for float32 and float64 alike.
The Riccati equation (paper eq. "Riccati") is solved by the structured
doubling algorithm (SDA) with a fixed number of doublings, so that the solver
is a plain `fori_loop`: jittable, vmappable over scenarios and
reverse-differentiable.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

#: Doublings of the SDA. The error contracts like r^(2^k) with r the spectral
#: radius of the closed loop; 30 doublings resolve any loop with r < 1 - 1e-8.
SDA_ITERATIONS = 30


def symmetrize(A: Array) -> Array:
    """Return (A + A^T) / 2 over the last two axes."""
    return 0.5 * (A + jnp.swapaxes(A, -1, -2))


def safe_sqrt(x: Array) -> Array:
    """√x with a zero (not NaN) gradient at x = 0: a silent sensor (π = 0) must not poison
    gradients through the loop with 0·∞."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def dare(Phi: Array, Gamma: Array, Q: Array, R: Array) -> Array:
    """Stabilising solution S of the discrete algebraic Riccati equation.

    S = Φ^T S Φ − Φ^T S Γ (R + Γ^T S Γ)^{-1} Γ^T S Φ + Q      (paper eq. Riccati)

    Structured doubling (Chu, Fan & Lin 2005) on the equivalent form
    S = Φ^T S (I + Γ R^{-1} Γ^T S)^{-1} Φ + Q. Requires (Φ, Γ) stabilisable
    and Q ≻ 0 (checked by `Scenario` validation, not here: this runs under jit).
    """
    n = Phi.shape[-1]
    eye = jnp.eye(n, dtype=Phi.dtype)
    # SDA iterates (A_k, B_k, H_k): A_k → 0, H_k → S; B_k starts at Γ R^{-1} Γ^T.
    B0 = Gamma @ jnp.linalg.solve(R, Gamma.T)

    def doubling(_, carry):
        A, B, H = carry
        W = eye + B @ H
        WA = jnp.linalg.solve(W, A)
        WB = jnp.linalg.solve(W, B)
        A_next = A @ WA
        B_next = symmetrize(B + A @ WB @ A.T)
        H_next = symmetrize(H + A.T @ H @ WA)
        return A_next, B_next, H_next

    _, _, S = jax.lax.fori_loop(0, SDA_ITERATIONS, doubling, (Phi, B0, symmetrize(Q)))
    return S


def dare_residual(S: Array, Phi: Array, Gamma: Array, Q: Array, R: Array) -> Array:
    """Max-abs residual of the Riccati equation relative to max |S| (a convergence check)."""
    BtS = Gamma.T @ S
    rhs = Phi.T @ S @ Phi - (BtS @ Phi).T @ jnp.linalg.solve(R + BtS @ Gamma, BtS @ Phi) + Q
    return jnp.max(jnp.abs(rhs - S)) / jnp.maximum(jnp.max(jnp.abs(S)), 1e-30)


def lqr_gain(Phi: Array, Gamma: Array, R: Array, S: Array) -> Array:
    """LQR gain G = (R + Γ^T S Γ)^{-1} Γ^T S Φ, so that u = −G x̂ (paper §III-A)."""
    BtS = Gamma.T @ S
    return jnp.linalg.solve(R + BtS @ Gamma, BtS @ Phi)


def lqr(Phi: Array, Gamma: Array, Q: Array, R: Array) -> tuple[Array, Array, Array]:
    """Return (G, S, M) with M = G^T (R + Γ^T S Γ) G, the weight of tr(M P_t) in the
    LQG cost identity (model §1.12)."""
    S = dare(Phi, Gamma, Q, R)
    G = lqr_gain(Phi, Gamma, R, S)
    M = symmetrize(G.T @ (R + Gamma.T @ S @ Gamma) @ G)
    return G, S, M


#: Up to this size (K sensors, or n states in `greedy`'s n×n form) `solve` is unrolled
#: elimination, and `greedy`'s objective is written with K×K quantities; above, loops.
MAX_UNROLLED_SENSORS = 6


def solve(A: Array, rhs: Array) -> Array:
    """A⁻¹ rhs for A = I + Π Y (K, K), rhs (K, n), or for a symmetric A ⪰ I.

    Gaussian elimination without pivoting: every leading principal minor of I + Π Y equals
    det(I + Π½ Y_k Π½) ≥ 1 and every pivot is a Schur complement of I + Π½ Y Π½ ⪰ I, so
    ≥ 1 (likewise for a symmetric A ⪰ I). Batched small LAPACK solves cost ~15 µs per 4×4
    system on CPU; elimination is elementwise work that XLA fuses across the batch. Up to
    `MAX_UNROLLED_SENSORS` it is unrolled (fastest); above, the unrolled program grows as
    K³ and K = 10 did not finish compiling in 15 minutes inside the planners, so it is a
    K-step loop (`_gauss_jordan`). Jittable, so written here rather than taken from LAPACK
    (whose batched solves also deadlock on jax 0.10 when two devices run them at once).
    """
    K = A.shape[0]
    if K > MAX_UNROLLED_SENSORS:
        return _gauss_jordan(A, rhs)
    rows = [A[i] for i in range(K)]
    right = [rhs[i] for i in range(K)]
    for j in range(K):  # forward elimination
        for i in range(j + 1, K):
            factor = rows[i][j] / rows[j][j]
            rows[i] = rows[i] - factor * rows[j]
            right[i] = right[i] - factor * right[j]
    out: list[Array] = [right[0]] * K
    for i in reversed(range(K)):  # back substitution
        acc = right[i]
        for k in range(i + 1, K):
            acc = acc - rows[i][k] * out[k]
        out[i] = acc / rows[i][i]
    return jnp.stack(out)


def _gauss_jordan(A: Array, rhs: Array) -> Array:
    """A⁻¹ rhs by K pivot-free Gauss–Jordan steps in a `fori_loop` (the pivots are those
    of Gaussian elimination, ≥ 1 here: `solve`); one-hot masks instead of dynamic
    indexing keep each step elementwise (fusable across a vmapped batch)."""
    K = A.shape[0]
    eye = jnp.eye(K, dtype=A.dtype)

    def step(j: Array, M: Array) -> Array:
        mask = eye[j]
        row = jnp.sum(mask[:, None] * M, axis=0)  # M[j]
        pivot_row = row / jnp.sum(mask * row[:K])  # M[j] / M[j, j]
        column = jnp.sum(M[:, :K] * mask[None, :], axis=1)  # M[:, j]
        # every row i ≠ j loses M[i, j]·pivot_row; row j becomes pivot_row
        return M - (column - mask)[:, None] * pivot_row[None, :]

    M = jax.lax.fori_loop(0, K, step, jnp.concatenate([A, rhs], axis=1))
    return M[:, K:]


def psd_factor(A: Array) -> Array:
    """A lower-triangular L with L Lᵀ = A for a symmetric PSD A (n, n), singular ones too.

    Pivot-free Cholesky in an n-step `fori_loop`; a pivot at or below rounding
    (n·ε·max diag A) zeroes its column, which is exact for a PSD matrix of lower rank up
    to that rounding. Jittable and LAPACK-free: jaxlib 0.10's batched LAPACK (eigh,
    Cholesky, triangular solves) deadlocks on CPU when two devices run it at once, as a
    seed-sharded DAgger step with greedy's n×n form did at K = 10.
    """
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    rows = jnp.arange(n)
    tol = n * jnp.finfo(A.dtype).eps * jnp.max(jnp.abs(jnp.diagonal(A)))

    def column(j: Array, L: Array) -> Array:
        mask = eye[j]
        row_j = jnp.sum(mask[:, None] * L, axis=0)  # L[j], zero from column j on
        residual = jnp.sum(A * mask[None, :], axis=1) - L @ row_j  # A[:, j] − L L[j]ᵀ
        pivot = jnp.sum(mask * residual)
        ok = pivot > tol
        root = jnp.sqrt(jnp.where(ok, pivot, 1.0))
        col = jnp.where((rows >= j) & ok, residual / root, 0.0)
        return L + col[:, None] * mask[None, :]

    # unrolled up to MAX_UNROLLED_SENSORS, as `solve` is
    unroll = n <= MAX_UNROLLED_SENSORS
    return jax.lax.fori_loop(0, n, column, jnp.zeros_like(A), unroll=unroll)


def information_posterior(P: Array, C: Array, pi: Array) -> Array:
    """P_t = (P⁻¹ + Cᵀ Π C)⁻¹ with n×n work, for K > n sensors (model §1.6).

    Square-root information form: with P = L Lᵀ (`psd_factor`, so a singular P is fine)
    and the QR factor R of the stacked (n + K) × n matrix [I; Π½ C L] (`_householder_r`,
    so RᵀR = I + Lᵀ Cᵀ Π C L ⪰ I and |R_jj| ≥ 1),

        P_t = L S⁻¹ Lᵀ = (R⁻ᵀ Lᵀ)ᵀ (R⁻ᵀ Lᵀ),

    PSD by construction; K n² + O(n³) work against the innovation form's K³. R comes from
    orthogonal reflections, not from factoring S = RᵀR: at a precision of 1e8 on a subset
    of the states, S's condition (~1e9) left float32 elimination with zero pivots (tested).
    The Kalman gain on the whitened innovation is P_t Cwᵀ (P Cᵀ (C P Cᵀ + W̃)⁻¹ = P_t Cᵀ W̃⁻¹).
    """
    L = psd_factor(P)
    root = solve(information_factor(C @ L, pi).T, L.T)  # R⁻ᵀ Lᵀ; Rᵀ triangular, |R_jj| ≥ 1
    return symmetrize(root.T @ root)


def information_factor(F: Array, pi: Array) -> Array:
    """The triangular R (n, n) with RᵀR = I + Fᵀ Π F, for F (K, n) and precisions π (K,):
    the QR factor of the stacked [I; Π½ F] (`_householder_r`), so |R_jj| ≥ 1 and S = RᵀR
    is never formed (its condition is R's squared)."""
    eye = jnp.eye(F.shape[1], dtype=F.dtype)
    return _householder_r(jnp.concatenate([eye, safe_sqrt(pi)[:, None] * F]))


def _householder_r(A: Array) -> Array:
    """The n×n triangular factor R of A = Q R (A (m, n), m ≥ n), by n Householder
    reflections in a `fori_loop`; one-hot masks instead of dynamic indexing keep each step
    elementwise across a vmapped batch. LAPACK's geqrf is the batched call that costs more
    under vmap and deadlocks on jaxlib 0.10 with two devices (see `psd_factor`)."""
    m, n = A.shape
    rows = jnp.arange(m)
    eye = jnp.eye(m, n, dtype=A.dtype)

    def reflect(j: Array, A: Array) -> Array:
        # products as broadcast sums: under vmap a batched dot of these sizes costs several
        # times the fused elementwise form on CPU (see `schemes.planning.matmul`)
        onehot = (jnp.arange(n) == j).astype(A.dtype)
        e_j = jnp.sum(eye * onehot[None, :], axis=1)  # the j-th unit vector of R^m
        x = jnp.where(rows >= j, jnp.sum(A * onehot[None, :], axis=1), 0.0)  # column j, rows ≥ j
        x_j = jnp.sum(e_j * x)
        norm = jnp.sqrt(jnp.sum(x * x))
        alpha = -jnp.where(x_j >= 0, 1.0, -1.0) * norm  # the sign that avoids cancellation
        v = x - alpha * e_j
        vv = jnp.sum(v * v)
        scale = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0)
        return A - (scale * v)[:, None] * jnp.sum(v[:, None] * A, axis=0)[None, :]

    unroll = n <= MAX_UNROLLED_SENSORS
    return jnp.triu(jax.lax.fori_loop(0, n, reflect, A, unroll=unroll)[:n])


def use_information_form(C: Array) -> bool:
    """Whether the filter runs in the n×n information form: more sensors than states."""
    num_sensors, num_states = C.shape
    return num_sensors > num_states


def kalman_gain_whitened(P: Array, C: Array, pi: Array) -> tuple[Array, Array]:
    """Kalman quantities in the precision-weighted form that is safe at π_k = 0.

    With L = diag(√π) the whitening of the total measurement noise (π_k is the
    precision 1/(σ_w,k² + σ_n,k²), zero for a silent sensor), the whitened rows
    Cw = L C and the whitened innovation covariance Z = Cw P Cw^T + I ⪰ I:

        K_t = P C^T (C P C^T + W̃)^{-1} = P Cw^T Z^{-1} L.

    Returns (Kw, Cw) with Kw = P Cw^T Z^{-1} the gain on the whitened innovation;
    a sensor with π_k = 0 has a zero row in Cw, so its gain column is exactly 0.
    """
    Cw = safe_sqrt(pi)[:, None] * C
    Z = Cw @ P @ Cw.T + jnp.eye(C.shape[0], dtype=P.dtype)
    # (Z^{-1} Cw P)^T = P Cw^T Z^{-1} since Z is symmetric. Z ⪰ I is SPD and well
    # conditioned, so `solve`'s pivot-free elimination is stable; it fuses across a
    # vmapped batch, where a batched LAPACK Cholesky and triangular solve cost more
    # (experiments/bench_ppo.py) and, on jaxlib 0.10, deadlock on two devices at K = 10.
    return solve(Z, Cw @ P).T, Cw


def kalman_gain(P: Array, C: Array, pi: Array) -> Array:
    """Kalman gain K_t (n, K) of paper eq. (K_t), from noise precisions π (K,)."""
    Kw, _ = kalman_gain_whitened(P, C, pi)
    return Kw * safe_sqrt(pi)[None, :]


def kalman_update(
    xhat: Array, P: Array, C: Array, pi: Array, innovation_w: Array
) -> tuple[Array, Array]:
    """Measurement update x̂_t, P_t (paper eqs. estimation, P_t).

    `innovation_w` is the whitened innovation L (ỹ − C x̂_{t|t-1}); a silent
    sensor's entry is ignored exactly. Up to n sensors the covariance is the Joseph form
    P_t = (I − K C) P (I − K C)^T + K W̃ K^T, written with whitened quantities
    (K W̃ K^T = Kw Kw^T), which is a sum of PSD terms and stays PSD in float32; with more
    sensors than states it is the n×n `information_posterior`, and the gain P_t Cwᵀ.
    """
    if use_information_form(C):
        P_post = information_posterior(P, C, pi)
        return xhat + P_post @ (C.T @ (safe_sqrt(pi) * innovation_w)), P_post
    Kw, Cw = kalman_gain_whitened(P, C, pi)
    return xhat + Kw @ innovation_w, _joseph(P, Kw, Cw)


def posterior_covariance(P: Array, C: Array, pi: Array) -> Array:
    """P_t of `kalman_update` alone (it does not depend on the innovation)."""
    if use_information_form(C):
        return information_posterior(P, C, pi)
    return _joseph(P, *kalman_gain_whitened(P, C, pi))


def _joseph(P: Array, Kw: Array, Cw: Array) -> Array:
    """(I − Kw Cw) P (I − Kw Cw)ᵀ + Kw Kwᵀ, symmetrised."""
    I_KC = jnp.eye(P.shape[0], dtype=P.dtype) - Kw @ Cw
    return symmetrize(I_KC @ P @ I_KC.T + Kw @ Kw.T)


def kalman_predict(
    x_post: Array, P_post: Array, u: Array, Phi: Array, Gamma: Array, V: Array
) -> tuple[Array, Array]:
    """Time update x̂_{t+1|t} = Φ x̂_t + Γ u_t, P_{t+1|t} = Φ P_t Φ^T + V (paper eqs. update1–2)."""
    return Phi @ x_post + Gamma @ u, symmetrize(Phi @ P_post @ Phi.T + V)
