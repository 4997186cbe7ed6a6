"""sc3jax: control-aware wireless bandwidth allocation for SC3 closed loops, in JAX.

The model is described in docs/model.md (cited as "model §N" throughout). Packages,
each importing only from those before it: `loop` (scenario, channel, control, env,
wrappers, reward) → `schemes` → `agents` → `evaluation` → `deploy` → `compat` → `cli`.
`devices` shards a batch's leading axis over every device (and process). `import
sc3jax` loads the loop, the schemes and the evaluator, not the trainers (`from sc3jax
import agents` does).
"""

from importlib import metadata as _metadata

from sc3jax import schemes
from sc3jax.configure import configure_cpu, initialize_distributed
from sc3jax.evaluation.evaluate import evaluate
from sc3jax.loop import channel, control, env, wrappers
from sc3jax.loop.scenario import Scenario, make_scenario, paper_scenario

try:
    __version__ = _metadata.version("sc3jax")
except _metadata.PackageNotFoundError:  # imported from a source tree that is not installed
    __version__ = "0+unknown"

__all__ = [
    "__version__",
    "Scenario",
    "channel",
    "configure_cpu",
    "control",
    "env",
    "evaluate",
    "initialize_distributed",
    "make_scenario",
    "paper_scenario",
    "schemes",
    "wrappers",
]
