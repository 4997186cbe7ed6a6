"""The scheme signature and registry (model §3).

Every scheme is a pure, jittable function

    scheme(key, state: EnvState, scenario: Scenario) -> B  (K,) in Hz

that uses only what the hub knows before it allocates: the channel `state.h2` and
the twin's prior (`state.xhat`, `state.P`). All but the `full` reference return
B_k ≥ 0 with Σ_k B_k ≤ B_max. A new scheme is a new module that decorates its
function with ``@register("name")`` and is imported by `sc3jax.schemes`.

A scheme with parameters (a trained actor) is a `BoundScheme`: a hashable
``factory(params) -> Scheme`` and the parameters, a pytree. The evaluator passes
the parameters as traced arguments, so every agent of one configuration shares
one compiled evaluation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
from flax import struct

from sc3jax.loop.env import EnvState
from sc3jax.loop.scenario import Scenario

Array = jax.Array
Scheme = Callable[[Array, EnvState, Scenario], Array]

#: name -> scheme, in registration order (the order tables list them in).
SCHEMES: dict[str, Scheme] = {}


def register(name: str) -> Callable[[Scheme], Scheme]:
    """Decorator: register a scheme under `name` (names are unique)."""

    def decorate(fn: Scheme) -> Scheme:
        if name in SCHEMES:
            raise ValueError(f"scheme: {name!r} is registered already")
        SCHEMES[name] = fn
        return fn

    return decorate


def scheme_names() -> tuple[str, ...]:
    """The registered scheme names, in registration order."""
    return tuple(SCHEMES)


def get_scheme(name: str) -> Scheme:
    """The scheme registered under `name`; unknown names raise a `ValueError` listing them."""
    try:
        return SCHEMES[name]
    except KeyError:
        raise ValueError(
            f"scheme: unknown scheme {name!r}; known schemes are {list(SCHEMES)}"
        ) from None


@dataclasses.dataclass(frozen=True)
class FixedScheme:
    """A parameter-free scheme as a factory (hashable by the function's identity)."""

    scheme: Scheme

    def __call__(self, params: Any) -> Scheme:
        return self.scheme


@struct.dataclass
class BoundScheme:
    """A scheme family and its parameters: ``factory(params)`` is the scheme.

    `factory` and `name` are static (hashable, part of a compiled program's identity),
    `params` is a pytree of arrays (traced).
    """

    factory: Callable[[Any], Scheme] = struct.field(pytree_node=False)
    params: Any = None
    name: str = struct.field(pytree_node=False, default="")

    @property
    def scheme(self) -> Scheme:
        return self.factory(self.params)


def bind(scheme: str | Scheme | BoundScheme, name: str = "") -> BoundScheme:
    """Any scheme reference as a `BoundScheme`: a registered name, a `Scheme` function, or
    a `BoundScheme` (renamed if `name` is given)."""
    if isinstance(scheme, BoundScheme):
        return scheme.replace(name=name) if name else scheme
    if isinstance(scheme, str):
        return BoundScheme(FixedScheme(get_scheme(scheme)), None, name or scheme)
    label = name or getattr(scheme, "__name__", "scheme")
    return BoundScheme(FixedScheme(scheme), None, label)
