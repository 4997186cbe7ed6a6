"""Allocation schemes (model §3) behind one signature, and their registry.

Importing this package registers the built-in schemes, in table order: equal,
sensing, communication, greedy, mpc, prescient (non-causal), full.
"""

from sc3jax.schemes import (  # noqa: F401 (register, in table order)
    baselines,
    communication,
    greedy,
    mpc,
    prescient,
    reference,
)
from sc3jax.schemes.actor import actor_scheme
from sc3jax.schemes.prescient import prescient_scheme
from sc3jax.schemes.registry import (
    FAMILIES,
    SCHEMES,
    BoundScheme,
    FixedScheme,
    Scheme,
    bind,
    episode_scheme,
    get_scheme,
    register,
    scheme_names,
)

__all__ = [
    "FAMILIES",
    "SCHEMES",
    "BoundScheme",
    "FixedScheme",
    "Scheme",
    "actor_scheme",
    "bind",
    "episode_scheme",
    "get_scheme",
    "prescient_scheme",
    "register",
    "scheme_names",
]
