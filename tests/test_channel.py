"""Channel model (sc3jax.loop.channel): path loss, Rayleigh fading, finite-blocklength rate and
rate-to-distortion map, checked against hand computations of the paper's formulas."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from sc3jax.loop import channel, scenario

# Paper defaults (§IV-A)
N0 = 10 ** (-174 / 10) * 1e-3  # W/Hz
T = 1e-3
EPS = 1e-5
P_TX = 0.1
B_MAX = 50e3


def ref_rate(B, h2, p=P_TX, N0=N0, T=T, eps=EPS):
    """Paper eq. (13) in float64 NumPy/SciPy, with the model §1.3 clamp, for B > 0."""
    B, h2 = np.broadcast_arrays(np.asarray(B, np.float64), np.asarray(h2, np.float64))
    gamma = h2 * p / (B * N0)
    shannon = B * np.log1p(gamma) / np.log(2)
    V = (1 - 1 / (1 + gamma) ** 2) * np.log2(np.e) ** 2
    r = shannon - np.sqrt(B * V / T) * stats.norm.isf(eps) + np.log2(B * T) / (2 * T)
    return np.clip(r, 0.0, shannon)


#: jitted: op by op, each new shape or dtype is tens of small compilations
_fbl_rate = jax.jit(channel.fbl_rate)


def rate(B, h2, p=P_TX, T=T, eps=EPS):
    return np.asarray(_fbl_rate(jnp.asarray(B), jnp.asarray(h2), p, N0, T, eps))


# --------------------------------------------------------------------------- rate


def test_q_inverse_matches_scipy(x64):
    for eps in (1e-9, 1e-5, 1e-3, 0.1, 0.5):
        np.testing.assert_allclose(float(channel.q_inverse(eps)), stats.norm.isf(eps), rtol=1e-10)


def test_fbl_rate_hand_computed_points(x64):
    # (B Hz, |h|², p W) — strong, medium, weak channels, varied power
    points = [
        (10e3, 1e-12, 0.1),
        (50e3, 3e-13, 0.1),
        (25e3, 1e-11, 0.1),
        (12.5e3, 8.8e-14, 0.1),
        (100e3, 1e-14, 0.1),
        (5e3, 2e-13, 1.0),
        (40e3, 5e-14, 0.01),
    ]
    for B, h2, p in points:
        # written out once more by hand, independently of ref_rate
        gamma = h2 * p / (B * N0)
        q_inv = stats.norm.isf(EPS)
        V = (1 - (1 + gamma) ** -2) * (1 / math.log(2)) ** 2
        r = (
            B * math.log1p(gamma) / math.log(2)
            - math.sqrt(B * V / T) * q_inv
            + math.log2(B * T) / (2 * T)
        )
        r = min(max(r, 0.0), B * math.log1p(gamma) / math.log(2))
        assert r > 0  # all these points are in the useful regime
        got = float(_fbl_rate(B, h2, p, N0, T, EPS))
        assert got == pytest.approx(r, rel=1e-10)
        assert got == pytest.approx(float(ref_rate(B, h2, p)), rel=1e-10)


def test_fbl_rate_float32_matches_reference():
    B = np.linspace(1e3, B_MAX, 50)
    for h2 in (1e-14, 1e-13, 1e-12, 1e-11):
        got = np.asarray(_fbl_rate(jnp.asarray(B, jnp.float32), h2, P_TX, N0, T, EPS))
        assert got.dtype == np.float32
        np.testing.assert_allclose(got, ref_rate(B, h2), rtol=2e-4, atol=1.0)


def test_fbl_rate_zero_at_zero_bandwidth():
    for h2 in (0.0, 1e-20, 1e-12, 1e-6):
        assert float(_fbl_rate(0.0, h2, P_TX, N0, T, EPS)) == 0.0
    R = _fbl_rate(jnp.zeros(4), jnp.full(4, 1e-12), P_TX, N0, T, EPS)
    assert np.all(np.asarray(R) == 0.0)


def test_fbl_rate_monotone_in_channel_gain(x64):
    """Over the useful SNR range (γ ≥ 0.01) the rate never decreases in |h|²."""
    for B in (1e3, 10e3, B_MAX):
        h2 = np.logspace(np.log10(0.01 * B * N0 / P_TX), -8, 3000)
        R = rate(B, h2)
        assert np.all(np.diff(R) >= -1e-12 * np.abs(R).max())
        assert R[-1] > 0


@pytest.mark.xfail(
    strict=True,
    reason="model §1.3 clamp: at γ ≲ 0.005 the clamp returns the (tiny) Shannon rate, at "
    "γ ~ 0.01-1 it returns 0, so R is not monotone in |h|² at very low SNR",
)
def test_fbl_rate_monotone_in_channel_gain_very_low_snr(x64):
    B = 10e3
    h2 = np.logspace(-22, -12, 3000)
    R = rate(B, h2)
    assert np.all(np.diff(R) >= -1e-12 * np.abs(R).max())


def test_fbl_rate_low_snr_sliver_is_negligible(x64):
    """Where the non-monotone clamp bites (γ < 0.01) the rate carries < 1 bit per cycle."""
    for B in np.linspace(1e3, B_MAX, 20):
        h2 = np.logspace(-26, np.log10(0.01 * B * N0 / P_TX), 500)
        assert np.all(rate(B, h2) * T < 1.0)


@pytest.mark.parametrize("h2", [1e-13, 1e-12, 1e-11, 1e-10])
def test_fbl_rate_monotone_in_bandwidth_strong_channel(x64, h2):
    B = np.unique(np.concatenate([[0.0], np.logspace(-3, np.log10(B_MAX), 2000),
                                  np.linspace(0, B_MAX, 5001)]))  # fmt: skip
    R = rate(B, h2)
    assert np.all(np.diff(R) >= -1e-12 * R.max())
    assert R[-1] > R[len(R) // 2] > 0


def test_fbl_rate_weak_channel_peaks_then_falls(x64):
    """model §1.3 note: for a weak channel R(B) rises, peaks and then falls again."""
    h2 = 1e-15
    B = np.linspace(0, B_MAX, 10001)
    R = rate(B, h2)
    i = int(np.argmax(R))
    assert 0 < i < len(B) - 1
    assert R[i] > 0
    assert R[-1] < 0.5 * R[i]
    # non-decreasing before the peak, non-increasing after it (unimodal on [0, B_max])
    assert np.all(np.diff(R[: i + 1]) >= -1e-9)
    assert np.all(np.diff(R[i:]) <= 1e-9)
    np.testing.assert_allclose(R[1:], ref_rate(B[1:], h2), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_fbl_rate_finite_and_clamped_on_grid(x64, dtype):
    g = np.array([8.8e-14, 2.2e-13, 3.2e-12, 3.4e-11])
    h2 = np.concatenate([[0.0], 1e-12 * g, 1e-3 * g, g, 10 * g])
    B = np.concatenate([[0.0, 1e-9, 1e-3, 1.0], np.linspace(100, 2 * B_MAX, 200)])
    Bg, hg = np.meshgrid(B, h2, indexing="ij")
    consts = [jnp.asarray(c, dtype) for c in (P_TX, N0, T, EPS)]  # as a scenario holds them
    R = np.asarray(_fbl_rate(jnp.asarray(Bg, dtype), jnp.asarray(hg, dtype), *consts))
    assert R.dtype == dtype
    assert np.all(np.isfinite(R))
    assert np.all(R >= 0)
    assert np.all(R[Bg == 0] == 0)
    pos = Bg > 0
    shannon = Bg[pos] * np.log1p(hg[pos] * P_TX / (Bg[pos] * N0)) / np.log(2)
    # float32: log2(1 + γ) at γ ~ 1e-10 is off by an ulp of 1, i.e. ~2e-7 B bit/s absolute
    rtol, atol = (1e-5, 3e-7 * Bg[pos]) if dtype == jnp.float32 else (1e-12, 1e-12)
    assert np.all(R[pos] <= shannon * (1 + rtol) + atol)


def test_fbl_rate_gradient_finite(x64):
    """The greedy allocator differentiates through the rate: gradients must stay finite,
    also at small bandwidths in float32 (B N0 ~ 1e-21 squared underflows) and at h = 0."""
    for dtype in (jnp.float32, jnp.float64):
        consts = [jnp.asarray(c, dtype) for c in (P_TX, N0, T, EPS)]
        B = jnp.asarray([0.0, 1e-9, 1e-6, 1e-3, 1.0, 100.0, 1e3, 1e4, B_MAX], dtype)
        h2 = jnp.asarray([0.0, 1e-25, 1e-15, 1e-13, 1e-11], dtype)
        dR = jax.jit(jax.vmap(jax.vmap(jax.grad(channel.fbl_rate, argnums=(0, 1)),
                                       (None, 0, None, None, None, None)),
                              (0, None, None, None, None, None)))  # fmt: skip
        dB, dh = dR(B, h2, *consts)
        assert dB.dtype == dtype
        assert np.all(np.isfinite(np.asarray(dB))), (dtype, dB)
        assert np.all(np.isfinite(np.asarray(dh)[1:])), (dtype, dh)  # dR/dh² at B = 0 is 0
    # and the gradient is right where the rate is smooth
    B0, h2, d = 20e3, 1e-12, 1.0
    g = float(jax.grad(lambda b: channel.fbl_rate(b, h2, P_TX, N0, T, EPS))(B0))
    fd = (ref_rate(B0 + d, h2) - ref_rate(B0 - d, h2)) / (2 * d)
    assert g == pytest.approx(float(fd), rel=1e-6)


def test_snr_zero_bandwidth():
    assert float(channel.snr(0.0, 1e-12, P_TX, N0)) == 0.0
    assert float(channel.snr(1e4, 1e-12, P_TX, N0)) == pytest.approx(1e-12 * P_TX / (1e4 * N0))


# --------------------------------------------------------------------------- geometry


def ref_path_loss(d, theta_deg):
    """Paper eqs. 9–11 at the suburban defaults, by hand."""
    A = 0.1 - 21.0
    Bpl = 20 * math.log10(d) + 20 * math.log10(4 * math.pi * 2e9 / 3e8) + 21.0
    return A / (1 + 4.88 * math.exp(-0.43 * (theta_deg - 4.88))) + Bpl


def test_path_loss_hand_computation(x64):
    for r in (0.0, 50.0, 1000.0, 2500.0, 5000.0):
        d = math.hypot(r, 100.0)
        theta = math.degrees(math.atan2(100.0, r))
        pl = float(channel.path_loss_db(d, theta))
        assert pl == pytest.approx(ref_path_loss(d, theta), rel=1e-12)
        g = float(channel.large_scale_gain(pl))
        assert g == pytest.approx(10 ** (-pl / 10), rel=1e-12)
    # directly below the hub: 20 log10(100) + 20 log10(4π·2e9/3e8) + η_LOS (almost pure LoS)
    pl_below = float(channel.path_loss_db(100.0, 90.0))
    expected = 40 + 20 * math.log10(4 * math.pi * 2e9 / 3e8) + 0.1
    assert pl_below == pytest.approx(expected, abs=1e-6)
    # vectorised
    d = np.array([100.0, 1000.0, 5000.0])
    th = np.array([90.0, 10.0, 1.0])
    np.testing.assert_allclose(
        channel.path_loss_db(d, th),
        [ref_path_loss(a, b) for a, b in zip(d, th, strict=True)],
        rtol=1e-12,
    )


def test_sensor_geometry_range_and_uniform_by_area():
    rng = np.random.default_rng(123)
    n = 5000
    d, theta = channel.sensor_geometry(rng, n)
    assert d.shape == theta.shape == (n,)
    assert np.all(d >= 100.0) and np.all(d <= math.hypot(5000.0, 100.0))
    assert np.all(theta > 0) and np.all(theta <= 90.0)
    np.testing.assert_allclose(d * np.sin(np.radians(theta)), 100.0, rtol=1e-9)
    r = np.sqrt(d**2 - 100.0**2)
    # uniform by area: (r/R)^2 ~ U(0, 1); fraction inside half the radius is 1/4
    frac = np.mean(r < 2500.0)
    assert abs(frac - 0.25) < 4 * math.sqrt(0.25 * 0.75 / n)
    assert abs(np.mean(r < 5000.0 / math.sqrt(2)) - 0.5) < 4 * math.sqrt(0.25 / n)
    assert stats.kstest((r / 5000.0) ** 2, "uniform").pvalue > 1e-3
    # uniform by radius would fail that test
    assert stats.kstest(r / 5000.0, "uniform").pvalue < 1e-6


def test_paper_gains_within_geometric_bounds():
    """Path loss grows with horizontal distance, so every paper g lies between the gains
    of a sensor directly below the hub and one at the rim."""
    g_max = 10 ** (-ref_path_loss(100.0, 90.0) / 10)
    d_rim = math.hypot(5000.0, 100.0)
    g_min = 10 ** (-ref_path_loss(d_rim, math.degrees(math.atan2(100.0, 5000.0))) / 10)
    for seed in range(3):
        g = np.asarray(scenario.paper_scenario(scenario_seed=seed).g, np.float64)
        assert np.all(g <= g_max * (1 + 1e-6)) and np.all(g >= g_min * (1 - 1e-6))


# --------------------------------------------------------------------------- fading


def test_rayleigh_draw_exponential():
    g = jnp.asarray([1e-13, 3e-12], jnp.float32)
    n = 20000
    keys = jax.random.split(jax.random.key(0), n)
    h2 = np.asarray(jax.jit(jax.vmap(channel.draw_channel, (0, None)))(keys, g), np.float64)
    assert h2.shape == (n, 2)
    assert np.all(h2 >= 0) and np.all(np.isfinite(h2))
    s = h2 / np.asarray(g, np.float64)
    for k in range(2):
        # mean g, Exp(1) shape
        assert abs(s[:, k].mean() - 1.0) < 4 / math.sqrt(n)
        assert stats.kstest(s[:, k], "expon").pvalue > 1e-3
    # independent across sensors
    assert abs(np.corrcoef(s[:, 0], s[:, 1])[0, 1]) < 4 / math.sqrt(n)
    # and across calls with different keys (a single key draws differently per sensor)
    one = np.asarray(channel.draw_channel(jax.random.key(1), jnp.full(8, 1.0)))
    assert len(np.unique(one)) == 8


# --------------------------------------------------------------------------- distortion


def test_distortion_precision_zero_throughput():
    lam = channel.distortion_precision(jnp.zeros(3), 0.005, jnp.asarray([0.1, 1.0, 50.0]))
    assert np.all(np.asarray(lam) == 0.0)
    var = channel.distortion_variance(jnp.zeros(2), 0.005, jnp.ones(2))
    assert np.all(np.isinf(np.asarray(var)))
    pi = channel.total_noise_precision(lam, 0.1)
    assert np.all(np.asarray(pi) == 0.0)


def test_distortion_precision_matches_formula(x64):
    rho = 0.005
    sig = 2.7
    for D in (1.0, 10.0, 100.0, 1234.5, 5000.0, 9000.0):  # 2ρD up to 90
        expected = (2.0 ** (2 * rho * D) - 1) / sig
        got = float(channel.distortion_precision(D, rho, sig))
        assert got == pytest.approx(expected, rel=1e-10)
        var = float(channel.distortion_variance(D, rho, sig))
        assert var == pytest.approx(sig / (2.0 ** (2 * rho * D) - 1), rel=1e-10)
    # tiny D: second-order Taylor expansion of 2^x − 1, x = 2ρD
    for D in (1e-8, 1e-5):
        x = 2 * rho * D * math.log(2)
        expected = (x + x**2 / 2) / sig
        got = float(channel.distortion_precision(D, rho, sig))
        assert got == pytest.approx(expected, rel=1e-9)


def test_distortion_precision_large_throughput_float32():
    D = jnp.asarray([1e3, 1e4, 1e5, 1e7, 1e30], jnp.float32)
    lam = np.asarray(channel.distortion_precision(D, jnp.float32(0.005), jnp.float32(1e-3)))
    assert lam.dtype == np.float32
    assert np.all(np.isfinite(lam)) and np.all(lam > 0)
    assert np.all(np.diff(lam) >= 0)
    # at that precision the distortion is negligible against the sensing noise: π → 1/σ_w²
    pi = np.asarray(channel.total_noise_precision(jnp.asarray(lam), jnp.float32(0.1)))
    assert np.all(np.isfinite(pi))
    np.testing.assert_allclose(pi[2:], 10.0, rtol=1e-5)


def test_total_noise_precision_formula(x64):
    lam = np.array([0.5, 2.0, 1e3])
    sw = np.array([0.1, 0.3, 2.0])
    np.testing.assert_allclose(
        channel.total_noise_precision(jnp.asarray(lam), jnp.asarray(sw)),
        1 / (sw + 1 / lam),
        rtol=1e-12,
    )


def test_fbl_rate_tiny_bandwidth_is_zero_not_inf():
    """float32: γ = h² p / (B N0) overflows for B ~ 1e-33 Hz; the rate must still be 0."""
    B = jnp.asarray([1e-38, 1e-33, 1e-20, 1e-6], jnp.float32)
    consts = [jnp.asarray(c, jnp.float32) for c in (P_TX, N0, T, EPS)]
    R = np.asarray(_fbl_rate(B, jnp.float32(1e-10), *consts))
    assert np.all(R == 0.0)
