"""Uplink channel of the SC3 loop (paper §II-B, §II-A eq. 6; model §1.1, §1.3–1.4, §2).

Air-to-ground path loss (paper eqs. 9–11), Rayleigh small-scale fading, the
finite-blocklength rate (Polyanskiy normal approximation) with the clamp of
model §1.3, and the rate-to-distortion map of eq. (6), written as a precision
so that a silent sensor is exact (no inf, no NaN).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

LOG2E = math.log2(math.e)
SPEED_OF_LIGHT = 3e8
#: Cap of the SNR γ inside the rate: a float32 bandwidth of ~1e-33 Hz must not give γ = inf
#: (model §1.3); no physical link comes near it.
SNR_CAP = 1e30
#: Cap of the exponent 2ρD ln 2 in the precision 2^{2ρD} − 1: e^69 ≈ 1e30 stays finite in
#: float32, and at the cap the distortion is ~1e-30 σ_y², i.e. negligible (model §1.4).
PRECISION_EXPONENT_CAP = 69.0


def path_loss_db(
    distance_m: Array | np.ndarray,
    elevation_deg: Array | np.ndarray,
    eta_los: float = 0.1,
    eta_nlos: float = 21.0,
    a: float = 4.88,
    b: float = 0.43,
    carrier_hz: float = 2e9,
) -> np.ndarray:
    """Mean air-to-ground path loss in dB (paper eqs. 9–11, Al-Hourani's model).

    PL = A / (1 + a exp(−b (θ − a))) + 20 log10(d) + 20 log10(4π f / c) + η_NLOS,
    with A = η_LOS − η_NLOS and θ the elevation angle in degrees.
    """
    d = np.asarray(distance_m, dtype=np.float64)
    theta = np.asarray(elevation_deg, dtype=np.float64)
    A = eta_los - eta_nlos
    B = 20 * np.log10(d) + 20 * np.log10(4 * np.pi * carrier_hz / SPEED_OF_LIGHT) + eta_nlos
    return A / (1 + a * np.exp(-b * (theta - a))) + B


def sensor_geometry(
    rng: np.random.Generator, num_sensors: int, radius_m: float = 5000.0, height_m: float = 100.0
) -> tuple[np.ndarray, np.ndarray]:
    """Sensors uniform by area in a disc, hub at the centre `height_m` up.

    Returns (distance in m, elevation angle in degrees), each (K,).
    """
    r = radius_m * np.sqrt(rng.uniform(size=num_sensors))
    distance = np.hypot(r, height_m)
    elevation = np.degrees(np.arctan2(height_m, r))
    return distance, elevation


def large_scale_gain(path_loss: np.ndarray) -> np.ndarray:
    """g_k = 10^(−PL_k / 10) (paper eq. 12)."""
    return 10.0 ** (-np.asarray(path_loss) / 10.0)


def draw_channel(key: Array, g: Array) -> Array:
    """|h_k|² = g_k |s_k|², |s_k|² ~ Exp(1) i.i.d. (Rayleigh, model §1.1)."""
    return g * jax.random.exponential(key, g.shape, dtype=g.dtype)


def q_inverse(eps: Array | float) -> Array:
    """Q^{-1}(ε), the inverse Gaussian tail function."""
    return -jax.scipy.special.ndtri(jnp.asarray(eps))


def snr(B: Array, h2: Array, p: Array, N0: Array) -> Array:
    """γ_k = |h_k|² p_k / (B_k N0); +inf-free: a zero bandwidth gives γ = 0."""
    B_safe = jnp.where(B > 0, B, 1.0)
    # (h2 p / N0) / B, not h2 p / (B N0): B N0 ~ 1e-21 and its square (in the
    # derivative) underflows float32, which made d gamma / dB = -inf.
    return jnp.where(B > 0, (h2 * p / N0) / B_safe, 0.0)


def fbl_rate(B: Array, h2: Array, p: Array, N0: Array, T: Array, eps: Array) -> Array:
    """Finite-blocklength rate R_k(B_k) in bit/s (paper eq. 13, model §1.3).

    R = B log2(1+γ) − sqrt(B V / T) Q^{-1}(ε) + log2(B T) / (2T),
    V = (1 − (1+γ)^{-2}) (log2 e)²,
    clamped to [0, B log2(1+γ)]: the normal approximation means nothing below
    zero, and its log2(BT)/(2T) term would exceed Shannon capacity at very low
    SNR. R = 0 exactly at B = 0. Broadcasts over its arguments.
    """
    positive = B > 0
    B_safe = jnp.where(positive, B, 1.0)
    # not h2 p / (B N0): see `snr`; capped so that a float32 B ~ 1e-33 Hz cannot give γ = inf
    gamma = jnp.minimum((h2 * p / N0) / B_safe, SNR_CAP)
    shannon = B_safe * jnp.log1p(gamma) * LOG2E  # log1p: exact at tiny γ in float32
    V = -jnp.expm1(-2 * jnp.log1p(gamma)) * LOG2E**2  # 1 − (1+γ)^{-2}, accurate at small γ
    disp = B_safe * V / T
    # sqrt'(0) = inf would give a NaN gradient where h = 0 (V = 0)
    disp_sqrt = jnp.where(disp > 0, jnp.sqrt(jnp.where(disp > 0, disp, 1.0)), 0.0)
    rate = shannon - disp_sqrt * q_inverse(eps) + jnp.log2(B_safe * T) / (2 * T)
    rate = jnp.clip(rate, 0.0, shannon)
    return jnp.where(positive, rate, 0.0)


def throughput_bits(rate: Array, T: Array) -> Array:
    """D_k = T R_k, bits per cycle."""
    return T * rate


def distortion_precision(D: Array, rho: Array, signal_var: Array) -> Array:
    """λ_k = 1/σ_n,k² = (2^{2ρD_k} − 1) / σ_y,k² (inverse of paper eq. 6).

    λ = 0 for D = 0 (the reading carries no information). `expm1` keeps small
    ρD accurate; the exponent is capped at `PRECISION_EXPONENT_CAP` so that float32
    never overflows.
    """
    exponent = jnp.minimum(2 * rho * D * math.log(2.0), PRECISION_EXPONENT_CAP)
    return jnp.expm1(exponent) / signal_var


def distortion_variance(D: Array, rho: Array, signal_var: Array) -> Array:
    """σ_n,k² = σ_y,k² / (2^{2ρD_k} − 1) (paper eq. 6); +inf where D = 0.

    For reporting only: the filter works with `distortion_precision`.
    """
    lam = distortion_precision(D, rho, signal_var)
    return jnp.where(lam > 0, 1.0 / jnp.where(lam > 0, lam, 1.0), jnp.inf)


def total_noise_precision(lam: Array, sigma_w2: Array) -> Array:
    """π_k = 1/(σ_w,k² + σ_n,k²) = λ_k / (1 + σ_w,k² λ_k); zero when λ_k = 0."""
    return lam / (1 + sigma_w2 * lam)
