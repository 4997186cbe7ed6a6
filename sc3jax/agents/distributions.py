"""Log-densities and entropies of the agents' action distributions (model §4, §6)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

Array = jax.Array
LOG_2PI = math.log(2 * math.pi)


def gaussian_log_prob(x: Array, mean: Array, log_std: Array) -> Array:
    """log N(x; μ, diag σ²) summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * LOG_2PI, axis=-1)


def gaussian_entropy(log_std: Array) -> Array:
    """Entropy of the diagonal Gaussian, Σ_k (½ log 2πe + log σ_k)."""
    return jnp.sum(0.5 + 0.5 * LOG_2PI + log_std, axis=-1)


def bernoulli_log_prob(mask: Array, logits: Array) -> Array:
    """Σ_k log Bernoulli(m_k; σ(ℓ_k)) = Σ_k [m_k log σ(ℓ_k) + (1 − m_k) log σ(−ℓ_k)]."""
    return jnp.sum(
        mask * jax.nn.log_sigmoid(logits) + (1.0 - mask) * jax.nn.log_sigmoid(-logits), axis=-1
    )


def bernoulli_entropy(logits: Array) -> Array:
    """Entropy of K independent Bernoullis, Σ_k [softplus(ℓ_k) − σ(ℓ_k) ℓ_k]
    (= Σ_k −p log p − (1 − p) log(1 − p), p = σ(ℓ))."""
    return jnp.sum(jax.nn.softplus(logits) - jax.nn.sigmoid(logits) * logits, axis=-1)


def squashed_sample(mean: Array, log_std: Array, noise: Array) -> tuple[Array, Array]:
    """a = tanh(u), u = μ + σ ε; log π(a) = log N(u; μ, σ²) − Σ log(1 − tanh(u)²), the
    correction in the stable form 2 (log 2 − u − softplus(−2u)) (SAC, model §6)."""
    u = mean + jnp.exp(log_std) * noise
    correction = jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
    return jnp.tanh(u), gaussian_log_prob(u, mean, log_std) - correction
