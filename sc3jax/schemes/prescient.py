"""`prescient`: the non-causal bound, every channel of the episode known in advance
(model §3.9).

Per episode, it reads the whole channel sequence from the episode's key
(`episode.channel_sequence`: the channels do not depend on the allocation) and minimises
the episode's summed expected cost Σ_t tr(M P_t) over the whole allocation sequence
(`planning.sequence_cost`). Starts: the sequences that the start schemes (greedy and mpc
by default, plus any trained agents given) play in that very episode, recorded with
`episode.run_episode`, and the constant equal splits over each subset of sensors (the
"corners": near instability the best sequences live there, where descent from greedy
never arrives). The best `descents` candidates by cost descend by
`planning.mirror_descent`; the best of all is replayed in the ordinary environment on
the episode's own draws, so its sampled cost sits in the same table as every other
scheme's. The chosen sequence is never worse than any start's on
this objective, so no start scheme beats it there on any episode; where a scheme beats it
on the sampled cost in expectation, the optimiser is too weak (`plan` reports the starts'
costs to measure that). `for_episode` also returns the start schemes' episodes by name:
they are those schemes' own evaluation on the same keys, so a sweep does not rerun them.

It needs ``signal_variance="innovation"`` (the default): then the covariance recursion
does not depend on the noise, and the objective is the exact expected cost given the
channels.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from sc3jax.loop import env
from sc3jax.loop.env import EnvState
from sc3jax.loop.scenario import Scenario
from sc3jax.schemes import planning
from sc3jax.schemes.episode import channel_sequence, cycle_keys, run_episode
from sc3jax.schemes.rates import peak_bandwidth
from sc3jax.schemes.registry import BoundScheme, Scheme, bind, register_family

Array = jax.Array

#: Defaults, sized on the paper scenario (model §3.9: the gap by restarts).
PRESCIENT_ITERATIONS = 40
PRESCIENT_DESCENTS = 16
PRESCIENT_STARTS = ("greedy", "mpc")


@dataclasses.dataclass(frozen=True)
class Prescient:
    """The `prescient` family: start schemes (registered names), descent iterations and
    how many of the best candidates (the starts' sequences and the corners, ranked by
    their cost) descend. A `BoundScheme` factory whose params are extra start schemes
    (e.g. trained agents, `BoundScheme`s)."""

    starts: tuple[str, ...] = PRESCIENT_STARTS
    iterations: int = PRESCIENT_ITERATIONS
    descents: int = PRESCIENT_DESCENTS

    def __call__(self, params: Any) -> Scheme:
        raise TypeError("prescient: non-causal; it plans per episode (use for_episode)")

    def for_episode(
        self, params: Any, key: Array, scenario: Scenario
    ) -> tuple[Scheme, dict[str, tuple[EnvState, dict[str, Array]]]]:
        """(the scheme that replays the sequence planned for the episode of `key`, the
        episodes the start schemes played in it by name: `start_names`)."""
        B_seq, _, _, runs = self._plan(params, key, scenario)

        def replay(cycle_key: Array, state: EnvState, scenario: Scenario) -> Array:
            return B_seq[jnp.minimum(state.t, B_seq.shape[0] - 1)]

        return replay, dict(zip(self.start_names(params), runs, strict=True))

    def start_names(self, params: Any) -> tuple[str, ...]:
        """Names of the start schemes: the registered `starts`, then the given ones' (a
        repeated name gets its position appended, e.g. ``drl#3``)."""
        names = [*self.starts, *(b.name or "start" for b in params or ())]
        return tuple(n if names.index(n) == i else f"{n}#{i}" for i, n in enumerate(names))

    def plan(self, params: Any, key: Array, scenario: Scenario) -> tuple[Array, Array, Array]:
        """(B (horizon, K), its summed expected cost, the summed expected costs of the
        sequences the start schemes play in this episode).

        Args:
          params: a tuple of extra start `BoundScheme`s (causal), or None.
          key: the episode key (as the evaluator derives it).
          scenario: an unbatched scenario with ``signal_variance="innovation"``.
        """
        return self._plan(params, key, scenario)[:3]

    def _plan(
        self, params: Any, key: Array, scenario: Scenario
    ) -> tuple[Array, Array, Array, list]:
        """`plan` and the start schemes' episodes (`run_episode` outputs)."""
        s = scenario
        if s.signal_variance != "innovation":
            raise ValueError("prescient: needs signal_variance='innovation' (the expected "
                             "cost must not depend on the noise), got "
                             f"{s.signal_variance!r}")  # fmt: skip
        h2 = channel_sequence(key, s)
        start, _ = env.reset(cycle_keys(key, s)[0], s)
        peaks = jax.vmap(lambda h: peak_bandwidth(h, s))(h2)

        def objective(W: Array) -> Array:
            B = planning.share_bandwidth(W, peaks, s.B_max)
            return planning.sequence_cost(B, h2, start.P, start.xhat, s)[0]

        schemes = [bind(name).scheme for name in self.starts] + [b.scheme for b in params or ()]
        runs = [run_episode(key, s, scheme) for scheme in schemes]
        played = jnp.stack([info["bandwidth"] for _, info in runs])
        corners = jnp.asarray(planning.subset_corners(s.num_sensors), h2.dtype)
        candidates = jnp.concatenate([
            planning.bandwidth_shares(played),
            jnp.repeat(corners[:, None, :], s.horizon, axis=1),
        ])  # fmt: skip
        f_candidates = jax.vmap(objective)(candidates)
        order = jnp.argsort(planning.nan_last(f_candidates))
        top = order[: min(self.descents, candidates.shape[0])]
        W, f = planning.mirror_descent(planning.batched_value_and_grad(objective),
                                       candidates[top], self.iterations)  # fmt: skip
        best = jnp.argmin(planning.nan_last(f))
        f_played = jax.vmap(lambda B: planning.sequence_cost(B, h2, start.P, start.xhat, s)[0])(
            played
        )  # each start's own sequence, exactly as played
        return planning.share_bandwidth(W[best], peaks, s.B_max), f[best], f_played, runs


def prescient_scheme(
    *agents: BoundScheme, starts: tuple[str, ...] = PRESCIENT_STARTS,
    iterations: int = PRESCIENT_ITERATIONS, descents: int = PRESCIENT_DESCENTS,
    name: str = "prescient",
) -> BoundScheme:  # fmt: skip
    """The `prescient` bound with extra start schemes, e.g. trained agents
    (`sc3jax.agents.as_scheme`), whose sequences also start the descent.

    Returns:
      A non-causal `BoundScheme` for `evaluation.evaluate` (planned per episode).
    """
    return BoundScheme(Prescient(tuple(starts), iterations, descents), tuple(agents), name)


@register_family("prescient", {"iters": ("iterations", int, 0, 10000),
                               "descents": ("descents", int, 1, 1024),
                               "mpc": ("with_mpc", int, 0, 1)})  # fmt: skip
def prescient(
    iterations: int = PRESCIENT_ITERATIONS, descents: int = PRESCIENT_DESCENTS, with_mpc: int = 1
) -> BoundScheme:
    """The registered `prescient` (``"prescient:iters=100,descents=3,mpc=1"`` by name;
    mpc=0 drops mpc from the starts)."""
    starts = PRESCIENT_STARTS if with_mpc else ("greedy",)
    return prescient_scheme(starts=starts, iterations=iterations, descents=descents)
