"""The scheme signature and registry (model §3).

Every scheme is a pure, jittable function

    scheme(key, state: EnvState, scenario: Scenario) -> B  (K,) in Hz

that uses only what the hub knows before it allocates: the channel `state.h2` and
the twin's prior (`state.xhat`, `state.P`). All but the `full` reference return
B_k ≥ 0 with Σ_k B_k ≤ B_max. A new scheme is a new module that decorates its
function with ``@register("name")`` and is imported by `sc3jax.schemes`.

A scheme with settings (`mpc`, `prescient`) is a family: ``@register_family`` names
its factory, and ``"mpc:H=3,S=8"`` is the member with those settings (ranges checked).

A scheme with parameters (a trained actor) is a `BoundScheme`: a hashable
``factory(params) -> Scheme`` and the parameters, a pytree. The evaluator passes
the parameters as traced arguments, so every agent of one configuration shares
one compiled evaluation. A non-causal `BoundScheme` (`prescient`) has a factory with
``for_episode(params, episode_key, scenario) -> (Scheme, start episodes)``: it plans per
episode from what the episode's key determines (`episode_scheme`), and returns, by name,
the episodes (`schemes.episode.run_episode` outputs) of the schemes it started from, which
are the evaluator's own episodes of those schemes (a sweep reads their rows from them).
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

#: name -> scheme, in registration order (the order tables list them in); a non-causal
#: family's default member (`prescient`) is a `BoundScheme`.
SCHEMES: dict[str, Any] = {}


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


@dataclasses.dataclass(frozen=True)
class SchemeFamily:
    """Schemes with parameters, named ``"name:P1=v1,P2=v2"`` (e.g. ``"mpc:H=3,S=8"``).

    `factory(**values)` makes the scheme (hashable, so that equal specs share one compiled
    evaluation); `params` maps each parameter's short name to (keyword, type, low, high),
    the allowed closed range; omitted parameters take the factory's defaults.
    """

    factory: Callable[..., Any]
    params: dict[str, tuple[str, type, float, float]]

    def make(self, name: str, spec: str) -> Any:
        """The member of settings `spec` ("P1=v1,P2=v2"; "" for the defaults).

        Args:
          name: the family's name (for messages).
          spec: comma-separated settings, each checked against its type and range.

        Returns:
          ``factory(**settings)``; a `ValueError` names a bad setting and its range.
        """
        values: dict[str, Any] = {}
        for item in filter(None, (part.strip() for part in spec.split(","))):
            short, sep, text = item.partition("=")
            if not sep or short.strip() not in self.params:
                raise ValueError(f"scheme {name}: parameter {item!r} is not P=value with P one "
                                 f"of {list(self.params)}")  # fmt: skip
            keyword, kind, low, high = self.params[short.strip()]
            try:
                value = kind(text.strip())
            except ValueError:
                value = None
            if value is None or not low <= value <= high:
                kind_name = "an integer" if kind is int else "a number"
                raise ValueError(f"scheme {name}: {short.strip()} must be {kind_name} in "
                                 f"[{low:g}, {high:g}], got {text.strip()!r}")  # fmt: skip
            values[keyword] = value
        return self.factory(**values)


#: Families of schemes with parameters; ``SCHEMES[name]`` is the family's default member.
FAMILIES: dict[str, SchemeFamily] = {}


def register_family(
    name: str, params: dict[str, tuple[str, type, float, float]]
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator of a factory ``(**params) -> scheme``: registers the family under `name` and
    its default member (``factory()``) as the scheme `name`."""

    def decorate(factory: Callable[..., Any]) -> Callable[..., Any]:
        register(name)(factory())
        FAMILIES[name] = SchemeFamily(factory, params)
        return factory

    return decorate


def get_scheme(name: str) -> Any:
    """The scheme registered under `name`, or a family member ``"family:P=v,..."``; unknown
    names and parameters out of range raise a `ValueError` that lists what is allowed."""
    family, sep, spec = name.partition(":")
    if sep and family in FAMILIES:
        return FAMILIES[family].make(family, spec)
    try:
        return SCHEMES[name]
    except KeyError:
        raise ValueError(
            f"scheme: unknown scheme {name!r}; known schemes are {list(SCHEMES)} "
            f"(with parameters: {', '.join(f + ':P=v,...' for f in FAMILIES)})"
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


def is_causal_scheme(name: Any) -> bool:
    """A registered scheme that allocates from the past alone (not a `BoundScheme` that
    plans whole episodes): what a DAgger teacher, a residual prior or a reference of a
    causal comparison must be."""
    return name in SCHEMES and not isinstance(get_scheme(name), BoundScheme)


def causal_scheme_names() -> tuple[str, ...]:
    """The registered causal schemes (`is_causal_scheme`), in registration order."""
    return tuple(name for name in SCHEMES if is_causal_scheme(name))


def is_non_causal(bound: BoundScheme) -> bool:
    """Whether `bound` plans per episode from the episode's key (e.g. `prescient`)."""
    return hasattr(bound.factory, "for_episode")


def episode_scheme(
    bound: BoundScheme, key: Array, scenario: Scenario
) -> tuple[Scheme, dict[str, Any]]:
    """(the scheme `bound` plays in the episode of `key`, the start episodes by name).

    A causal scheme plays its one scheme and has no starts; a non-causal family (a factory
    with ``for_episode(params, key, scenario)``, e.g. `prescient`) plays the sequence it
    planned for that episode, and its starts are the ``(final state, per-cycle info)`` of
    each scheme it started from in that episode."""
    if not is_non_causal(bound):
        return bound.scheme, {}
    return bound.factory.for_episode(bound.params, key, scenario)


def bind(scheme: str | Scheme | BoundScheme, name: str = "") -> BoundScheme:
    """Any scheme reference as a `BoundScheme`: a registered name, a `Scheme` function, or
    a `BoundScheme` (renamed if `name` is given)."""
    if isinstance(scheme, BoundScheme):
        return scheme.replace(name=name) if name else scheme
    if isinstance(scheme, str):
        found = get_scheme(scheme)
        if isinstance(found, BoundScheme):  # a non-causal family member
            return found.replace(name=name or scheme)
        return BoundScheme(FixedScheme(found), None, name or scheme)
    label = name or getattr(scheme, "__name__", "scheme")
    return BoundScheme(FixedScheme(scheme), None, label)
