"""sc3jax: control-aware wireless bandwidth allocation for SC3 closed loops, in JAX.

See README.md; the science is in the paper, every open detail in SPEC.md.
"""

from sc3jax import allocation, channel, control, env
from sc3jax.evaluate import evaluate
from sc3jax.scenario import Scenario, make_scenario, paper_scenario

__all__ = [
    "Scenario",
    "allocation",
    "channel",
    "control",
    "env",
    "evaluate",
    "make_scenario",
    "paper_scenario",
]
