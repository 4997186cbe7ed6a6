"""Allocation schemes (model §3) behind one signature, and their registry.

Importing this package registers the built-in schemes, in table order: equal,
sensing, communication, greedy, full.
"""

from sc3jax.schemes import baselines, communication, greedy, reference  # noqa: F401 (register)
from sc3jax.schemes.actor import actor_scheme
from sc3jax.schemes.registry import (
    SCHEMES,
    BoundScheme,
    FixedScheme,
    Scheme,
    bind,
    get_scheme,
    register,
    scheme_names,
)

__all__ = [
    "SCHEMES",
    "BoundScheme",
    "FixedScheme",
    "Scheme",
    "actor_scheme",
    "bind",
    "get_scheme",
    "register",
    "scheme_names",
]
