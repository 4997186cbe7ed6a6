"""`mpc`: a receding-horizon planner over sampled future channels (model §3.8).

Each cycle it minimises the expected cost of the next H cycles,

    tr(M P_t(B_t)) + (1/S) Σ_s Σ_{τ=1}^{H-1} tr(M P_{t+τ}(B_{s,τ})),

over the allocation B_t of this cycle (shared by all paths) and one allocation B_{s,τ} per
later cycle of each of S sampled channel paths (|h|² = g · Exp(1), drawn from the scheme's
key: a sample-average two-stage program), through the covariance recursion of
`planning.sequence_cost`, and applies B_t. Starts: greedy's answer with greedy continued
along every path, and the best constant equal split over a subset of sensors (a
"corner"); both descend by `planning.mirror_descent`. With H = 1 it is greedy's objective
from greedy's answer, so it matches greedy (tested); it is never worse than its greedy
start on its own sampled objective.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from sc3jax.loop.env import EnvState
from sc3jax.loop.scenario import Scenario
from sc3jax.schemes import planning
from sc3jax.schemes.greedy import greedy, greedy_search
from sc3jax.schemes.rates import peak_bandwidth
from sc3jax.schemes.registry import register_family

Array = jax.Array

#: Defaults, sized on the paper scenario (model §3.8: cost vs H, S and the time per cycle).
MPC_HORIZON = 3
MPC_PATHS = 4
MPC_ITERATIONS = 10
#: Iterations of greedy's search along the sampled paths (its starts; 5 reach the cost of 15
#: there, measured on the paper scenario, at a third of the time).
MPC_PATH_ITERATIONS = 5


@dataclasses.dataclass(frozen=True)
class MPC:
    """The `mpc` scheme with horizon H (cycles), S sampled paths and descent iterations
    (hashable: equal settings share one compiled evaluation)."""

    horizon: int = MPC_HORIZON
    paths: int = MPC_PATHS
    iterations: int = MPC_ITERATIONS
    path_iterations: int = MPC_PATH_ITERATIONS

    def __call__(self, key: Array, state: EnvState, scenario: Scenario) -> Array:
        """B (K,) of this cycle (the scheme signature, model §3)."""
        return self.plan(key, state, scenario)[0]

    def plan(self, key: Array, state: EnvState, scenario: Scenario) -> tuple[Array, Array, Array]:
        """(B (K,), planned objective, objective of the greedy start) on the paths of `key`."""
        s = scenario
        K, later = s.num_sensors, self.horizon - 1
        h2_paths = s.g * jax.random.exponential(key, (self.paths, later, K), state.h2.dtype)
        peaks = jnp.concatenate([
            peak_bandwidth(state.h2, s)[None],
            jax.vmap(lambda h2: peak_bandwidth(h2, s))(h2_paths.reshape(-1, K)),
        ])  # fmt: skip

        def split(W: Array) -> tuple[Array, Array]:
            """Rows (1 + S(H−1), K) -> bandwidths of this cycle (K,) and of the paths."""
            B = planning.share_bandwidth(W, peaks, s.B_max)
            return B[0], B[1:].reshape(self.paths, later, K)

        def objective(W: Array) -> Array:
            B_now, B_paths = split(W)
            P_post = planning.posterior(state.P, state.xhat, state.h2, B_now, s)
            P_next = planning.predict(P_post, s)
            future = jax.vmap(
                lambda B, h2: planning.sequence_cost(B, h2, P_next, state.xhat, s)[0]
            )(B_paths, h2_paths)
            return planning.expected_cost(P_post, s) + jnp.mean(future)

        value_and_grad = planning.batched_value_and_grad(objective)
        W_greedy = self._greedy_start(key, state, s, h2_paths)
        corners = jnp.asarray(planning.subset_corners(K), state.h2.dtype)
        W_corners = jnp.repeat(corners[:, None, :], 1 + self.paths * later, axis=1)
        f_corners = jax.vmap(objective)(W_corners)
        W0 = jnp.stack([W_greedy, W_corners[jnp.argmin(planning.nan_last(f_corners))]])
        f_greedy = objective(W_greedy)
        W, f = planning.mirror_descent(value_and_grad, W0, self.iterations)
        best = jnp.argmin(planning.nan_last(f))
        return split(W[best])[0], f[best], f_greedy

    def _greedy_start(
        self, key: Array, state: EnvState, scenario: Scenario, h2_paths: Array
    ) -> Array:
        """Shares (1 + S(H−1), K): greedy now, then greedy's search (`path_iterations`
        steps) along each sampled path."""
        s = scenario
        B_now = greedy(key, state, s)
        P_next = planning.predict(planning.posterior(state.P, state.xhat, state.h2, B_now, s), s)

        def along(h2_path: Array) -> Array:
            def cycle(P: Array, h2: Array) -> tuple[Array, Array]:
                here = state.replace(P=P, h2=h2)
                B = greedy_search(here, s, self.path_iterations)
                return planning.predict(planning.posterior(P, state.xhat, h2, B, s), s), B

            return jax.lax.scan(cycle, P_next, h2_path)[1]

        B_paths = jax.vmap(along)(h2_paths).reshape(-1, s.num_sensors)
        return planning.bandwidth_shares(jnp.concatenate([B_now[None], B_paths]))


@register_family("mpc", {"H": ("horizon", int, 1, 40), "S": ("paths", int, 1, 256),
                         "iters": ("iterations", int, 0, 1000)})  # fmt: skip
def mpc(
    horizon: int = MPC_HORIZON, paths: int = MPC_PATHS, iterations: int = MPC_ITERATIONS
) -> MPC:
    """The `mpc` scheme of these settings (``"mpc:H=3,S=8,iters=10"`` by name)."""
    return MPC(horizon, paths, iterations)
