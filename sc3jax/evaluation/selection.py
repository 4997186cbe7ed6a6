"""Keeping the better of several trained candidates, judged on validation episodes
(model §7).

A run that trains several presets of one agent (`sc3jax train --select`, and by default
at `agents.apg.MANY_SENSORS` sensors or more) keeps the first, the *primary* (the preset
measured best over the most points), unless another *beats* it on validation episodes:
the paired difference of the seed-averaged agents on common random numbers, with its
95% CI wholly below 0, the rule behind every "beats" in this project. The difference is
taken of the conditional cost (`loop.reward.conditional_cost`): the expected per-cycle
cost given each episode's channels and estimates, the same expectation as the sampled
cost's without the state noise, so a lead of a few tenths of a percent that the sampled
cost's noise hides is resolved (model §7). Demanding a win
rather than a lower mean keeps the primary where the candidates tie (a coin toss on
noise would otherwise swap a planner correction that beats mpc for a network that ties
it). The validation key must be one that neither training nor the reported evaluation
uses, or the choice would be fitted to the episodes it is judged on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np

from sc3jax.evaluation.evaluate import (
    PAIRED_METRICS,
    EvalResult,
    PairedDifference,
    episode_values,
    evaluate,
    paired_difference,
    pooled,
)
from sc3jax.loop.scenario import Scenario
from sc3jax.schemes.registry import BoundScheme


@dataclasses.dataclass(frozen=True)
class Selection:
    """The outcome of `select_candidate`.

    Attributes:
      chosen: the candidate kept.
      primary: the first candidate, kept unless another beats it.
      validation: every candidate's seeds pooled (`evaluation.pooled`), by name.
      versus_primary: each other candidate's paired difference to the primary in
        `metric` (seed-averaged, per validation episode): the evidence of the choice.
      eligible: the candidates that could be chosen (no non-finite validation episode,
        in the cost or in `metric`, and no larger diverged fraction than the primary's).
      metric: what was paired (`evaluation.PAIRED_METRICS`).
    """

    chosen: str
    primary: str
    validation: dict[str, EvalResult]
    versus_primary: dict[str, PairedDifference]
    eligible: tuple[str, ...]
    metric: str = "conditional_cost"

    def to_dict(self) -> dict[str, Any]:
        """A JSON record: the choice, each candidate's validation costs and its paired
        differences to the primary (in `metric`, with the verdict that decided, and in
        the sampled cost, for comparison)."""
        candidates = {}
        primary = self.validation[self.primary]
        for name, result in self.validation.items():
            entry: dict[str, Any] = {
                **{k: getattr(result, k) for k in ("cost_mean", "cost_ci95", "conditional_cost",
                                                   "diverged", "nonfinite", "episodes")},
                "eligible": name in self.eligible}  # fmt: skip
            if name in self.versus_primary:
                diff = self.versus_primary[name]
                sampled = paired_difference(result, primary, "cost")
                entry.update(vs_primary_mean=diff.diff_mean, vs_primary_ci95=diff.diff_ci95,
                             vs_primary=diff.verdict, vs_primary_cost_mean=sampled.diff_mean,
                             vs_primary_cost_ci95=sampled.diff_ci95,
                             vs_primary_cost=sampled.verdict)  # fmt: skip
            candidates[name] = entry
        return {"chosen": self.chosen, "primary": self.primary, "metric": self.metric,
                "candidates": candidates}  # fmt: skip

    def summary_line(self) -> str:
        """One line for a person: what was kept and on what evidence."""
        parts = [f"{name} {diff.diff_mean:+.4g} ± {diff.diff_ci95:.2g} ({diff.verdict})"
                 for name, diff in self.versus_primary.items()]  # fmt: skip
        metric = "conditional cost" if self.metric == "conditional_cost" else "cost"
        return (f"selection on validation episodes: kept {self.chosen}; {metric} against "
                f"{self.primary}: {', '.join(parts)}")  # fmt: skip


#: What validation pairs: the conditional cost (module docstring).
VALIDATION_METRIC = "conditional_cost"


def select_candidate(
    validation: Mapping[str, Sequence[EvalResult]], metric: str = VALIDATION_METRIC
) -> Selection:
    """Keep the primary (the first candidate) unless another beats it on validation.

    Args:
      validation: candidate name -> its seeds' evaluations, every one on the same
        validation key and number of episodes (insertion order: the primary first).
      metric: what is paired per episode, one of `evaluation.PAIRED_METRICS` (default
        the conditional cost; "cost" pairs the sampled cost).

    Returns:
      The `Selection`: among the eligible candidates whose seed-averaged paired
      difference to the primary has its 95% CI below 0, the one with the lowest pooled
      mean of `metric`; the primary if there is none.

    Raises:
      ValueError: no candidate, a candidate without evaluations, evaluations of
        different episode counts (they would not be paired), or an unknown metric.
    """
    if not validation:
        raise ValueError("select_candidate: no candidates")
    if metric not in PAIRED_METRICS:
        raise ValueError(f"select_candidate: metric must be one of {PAIRED_METRICS}, "
                         f"got {metric!r}")  # fmt: skip
    counts = {r.episodes for results in validation.values() for r in results}
    if any(not results for results in validation.values()) or len(counts) != 1:
        raise ValueError("select_candidate: every candidate needs evaluations on the same "
                         f"number of validation episodes, got {sorted(counts)}")  # fmt: skip
    pools = {name: pooled(name, list(results)) for name, results in validation.items()}
    primary, *challengers = pools
    versus = {name: paired_difference(pools[name], pools[primary], metric)
              for name in challengers}  # fmt: skip
    eligible = tuple(name for name in pools
                     if pools[name].nonfinite == 0
                     and np.isfinite(episode_values(pools[name], metric)).all()
                     and pools[name].diverged <= pools[primary].diverged)  # fmt: skip
    winners = [name for name in challengers
               if name in eligible and versus[name].verdict == "beats"]  # fmt: skip
    chosen = (min(winners, key=lambda name: episode_values(pools[name], metric).mean())
              if winners else primary)  # fmt: skip
    return Selection(chosen, primary, pools, versus, eligible, metric)


def validate_candidates(
    scenario: Scenario,
    candidates: Mapping[str, Sequence[BoundScheme]],
    key: jax.Array,
    episodes: int,
    split_episodes: bool = False,
) -> dict[str, list[EvalResult]]:
    """Evaluate every candidate's seeds on the same validation episodes.

    Args:
      scenario: the scenario the candidates were trained in.
      candidates: name -> its trained agents (`agents.seed_schemes`), the primary first.
      key: the validation key (one no training and no reported evaluation uses).
      episodes: validation episodes per agent.
      split_episodes: split the episodes over this process's devices (`evaluate`).

    Returns:
      name -> one `EvalResult` per agent, the input for `select_candidate`.
    """
    return {name: [evaluate(scenario, agent, key, episodes, split_episodes=split_episodes)
                   for agent in agents]
            for name, agents in candidates.items()}  # fmt: skip
