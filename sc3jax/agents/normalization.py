"""Running observation statistics (SB3 `VecNormalize`-style, model §4)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from sc3jax.loop.env import Observation

Array = jax.Array


@struct.dataclass
class RunningStats:
    """Running mean / variance of each observation group (SB3 `RunningMeanStd`)."""

    mean: Observation
    var: Observation
    count: Array

    @classmethod
    def create(cls, sizes: tuple[int, ...], dtype: Any = jnp.float32) -> RunningStats:
        zeros = Observation(*(jnp.zeros((s,), dtype) for s in sizes))
        ones = Observation(*(jnp.ones((s,), dtype) for s in sizes))
        return cls(zeros, ones, jnp.asarray(1e-4, dtype))

    def update(self, batch: Observation) -> RunningStats:
        """Chan et al.'s parallel update with a batch (B, ...) of observations."""
        n = jnp.asarray(jax.tree.leaves(batch)[0].shape[0], self.count.dtype)
        total = self.count + n
        b_mean = jax.tree.map(lambda x: jnp.mean(x, 0), batch)
        b_var = jax.tree.map(lambda x: jnp.var(x, 0), batch)
        delta = jax.tree.map(jnp.subtract, b_mean, self.mean)
        mean = jax.tree.map(lambda m, d: m + d * n / total, self.mean, delta)
        var = jax.tree.map(
            lambda v, bv, d: (v * self.count + bv * n + d**2 * self.count * n / total) / total,
            self.var,
            b_var,
            delta,
        )
        return RunningStats(mean, var, total)

    def normalize(self, obs: Observation, clip: float) -> Observation:
        return jax.tree.map(
            lambda x, m, v: jnp.clip((x - m) / jnp.sqrt(v + 1e-8), -clip, clip),
            obs,
            self.mean,
            self.var,
        )
