"""Evaluation (model §7): common-random-number evaluation of any scheme, and sweeps.

`evaluation.evaluate` never imports an agent: a trained agent reaches it as a
`BoundScheme` (`sc3jax.agents.as_scheme`). `evaluation.sweep` trains agents for
its `drl` rows and is imported on its own (`from sc3jax.evaluation import sweep`).
"""

from sc3jax.evaluation.evaluate import (
    PAIRED_METRICS,
    RESULT_KEYS,
    EvalResult,
    episode_metrics,
    evaluate,
    evaluate_many,
    evaluate_stacked,
    evaluate_timed,
    format_table,
    paired_difference,
    pooled,
    rollout,
    summarize,
)

__all__ = [
    "PAIRED_METRICS",
    "RESULT_KEYS",
    "EvalResult",
    "episode_metrics",
    "evaluate",
    "evaluate_many",
    "evaluate_stacked",
    "evaluate_timed",
    "format_table",
    "paired_difference",
    "pooled",
    "rollout",
    "summarize",
]
