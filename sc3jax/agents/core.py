"""What every agent shares: config checks, the masked mean, typed keys, the progress line,
and the compile cache behind `train` / `train_many`.

An agent is a module that builds an `AgentSpec` (see `sc3jax.agents.registry`) whose
`make_train(config)` returns a pure ``train(key, scenario) -> (state, metrics)``.
`train` and `train_many` here jit it once per (config, shapes, options) for every agent.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Iterable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from sc3jax import devices
from sc3jax.loop.scenario import Scenario

Array = jax.Array

#: `compiler_options` for short runs (tests, smoke checks): about half the XLA:CPU compile
#: time, a little slower to run.
FAST_COMPILE = {"xla_backend_optimization_level": 0}


# --------------------------------------------------------------------------- config checks


def is_int(value: Any) -> bool:
    """An int that is not a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


def is_real(value: Any) -> bool:
    """A finite int or float that is not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def is_traced(value: Any) -> bool:
    """A traced hyperparameter (`train_many`'s `hyperparameters`): checked on the host,
    as concrete values, before tracing, so the config's checks skip it."""
    return isinstance(value, jax.core.Tracer)


class ConfigChecker:
    """Validation of a config dataclass's fields; every failure names `Type.field`, the
    allowed range and the value (one `ValueError`)."""

    def __init__(self, config: Any) -> None:
        self.config = config

    def require(self, ok: bool, name: str, rule: str) -> None:
        if not ok:
            value = getattr(self.config, name)
            raise ValueError(f"{type(self.config).__name__}.{name}: {rule}, got {value!r}")

    def ints(self, names: Iterable[str], minimum: int) -> None:
        for name in names:
            v = getattr(self.config, name)
            self.require(is_int(v) and v >= minimum, name, f"must be an int >= {minimum}")

    def bools(self, names: Iterable[str]) -> None:
        for name in names:
            self.require(isinstance(getattr(self.config, name), bool), name, "must be a bool")

    def positive(self, names: Iterable[str]) -> None:
        for name in names:
            v = getattr(self.config, name)
            if not is_traced(v):
                self.require(is_real(v) and v > 0, name, "must be a finite number > 0")

    def non_negative(self, names: Iterable[str]) -> None:
        for name in names:
            v = getattr(self.config, name)
            if not is_traced(v):
                self.require(is_real(v) and v >= 0, name, "must be a finite number >= 0")

    def interval(self, name: str, low: float, high: float, closed_low: bool) -> None:
        v = getattr(self.config, name)
        if is_traced(v):
            return
        inside = is_real(v) and (low <= v if closed_low else low < v) and v <= high
        self.require(inside, name, f"must lie in {'[' if closed_low else '('}{low:g}, {high:g}]")

    def choice(self, name: str, choices: Iterable[str]) -> None:
        choices = tuple(choices)
        self.require(getattr(self.config, name) in choices, name, f"must be one of {choices}")

    def unnormalised_tokens(self) -> None:
        """The sensor-token network (model §6.4) takes no observation normalisation."""
        tokens = self.config.network == "tokens"
        self.require(not (tokens and self.config.normalize_obs), "normalize_obs",
                     "must be off with network 'tokens' (its features are scaled by "
                     "construction)")  # fmt: skip


# --------------------------------------------------------------------------- small pieces


def masked_mean(x: Array, mask: Array) -> Array:
    """Mean of the finite entries of `x` where `mask`; NaN where there are none (a metric
    of "no episode ended in this update" must not read as 0)."""
    mask = mask & jnp.isfinite(x)
    n = jnp.sum(mask)
    return jnp.where(n > 0, jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(n, 1), jnp.nan)


def as_typed_key(key: Array) -> Array:
    """Accept both `jax.random.key` (typed) and legacy `PRNGKey` (uint32) keys."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key
    return jax.random.wrap_key_data(key)


class _Progress:
    """Host-side display state of the progress line (first report time, last print)."""

    start: float = 0.0
    start_steps: float = 0.0
    last: float = 0.0


def report_progress(
    tag: str, update: Array, env_steps: Array, cost: Array, every: int, total: int
) -> None:
    """Print `steps/total, steps/s, mean cost`, at most every 2 s (via jax.debug.callback).

    The rate counts from the first report, so compilation is not in it. Under
    `train_many` the values arrive batched over agents: their mean is shown.
    """
    now = time.perf_counter()
    steps = float(np.mean(env_steps))
    if int(np.max(update)) <= every:
        _Progress.start, _Progress.start_steps, _Progress.last = now, steps, 0.0
    if now - _Progress.last < 2.0 and steps < total:
        return
    _Progress.last = now
    rate = (steps - _Progress.start_steps) / max(now - _Progress.start, 1e-9)
    rate_text = f"{rate:>8.0f} steps/s" if steps > _Progress.start_steps else " " * 16
    print(f"[{tag}] {steps:>9.0f}/{total} env-steps  {rate_text}  "
          f"mean cost {float(np.nanmean(cost)):.4g}", flush=True)  # fmt: skip


def report_every(tag: str, update: Array, metrics: dict[str, Array], config: Any) -> None:
    """Inside a trainer's step: `report_progress` after every `config.progress_every`-th
    update and after the last (`config.num_updates`); nothing when progress_every is 0."""
    if not config.progress_every:
        return
    jax.lax.cond(
        (update % config.progress_every == 0) | (update == config.num_updates),
        lambda: jax.debug.callback(
            report_progress,
            tag,
            update,
            metrics["env_steps"],
            metrics["cost"],
            config.progress_every,
            config.total_steps,
        ),  # fmt: skip
        lambda: None,
    )


# --------------------------------------------------------------------------- compile cache


@functools.lru_cache(maxsize=32)
def compiled_train(
    make_train: Callable[[Any], Callable],
    config: Any,
    batched: bool,
    options: tuple[tuple[str, Any], ...],
    traced: tuple[str, ...] = (),
    mesh: Mesh | None = None,
) -> Callable:
    """`jax.jit` of `make_train(config)` (mapped over a leading axis when `batched`),
    cached per arguments: one compilation per config, batching, mesh and compiler options
    (and input shapes).

    With `traced` field names, the function takes a third argument, a dict of those
    fields' values (traced leaves: one program for every value, rejax-style), which
    replace the config's before `make_train` builds the trainer. Batched, with `mesh`
    each device maps its own block of agents (`devices.map_blocks`; the inputs placed by
    `devices.spread`), without it the inputs' placement decides (`devices.map_leading`).
    """
    if traced:

        def fn(key: Array, scenario: Scenario, values: dict[str, Array]) -> Any:
            return make_train(dataclasses.replace(config, **values))(key, scenario)
    else:
        fn = make_train(config)
    fn = devices.map_stack(fn, mesh=mesh) if batched else fn
    return jax.jit(fn, compiler_options=dict(options) or None)


Step = Callable[[Any, Scenario], tuple[Any, dict[str, Array]]]


def scan_records(step: Step, state: Any, scenario: Scenario, length: int) -> tuple[Any, dict]:
    """`length` records (PPO updates, off-policy logging cycles) of `step` as one
    `lax.scan`: (state after them, metrics with a leading (length,) axis)."""
    return jax.lax.scan(lambda s, _: step(s, scenario), state, None, length=length)


def scanned_train(
    init_state: Callable[[Array, Scenario, Any], Any],
    make_step: Callable[[Any], Step],
    num_records: Callable[[Any], int],
) -> Callable[[Any], Callable[[Array, Scenario], tuple[Any, dict]]]:
    """An agent's `make_train`: config -> ``train(key, scenario)`` = a fresh state, then
    all `num_records(config)` records of `make_step(config)` in one scan (every agent's)."""

    def make_train(config: Any) -> Callable[[Array, Scenario], tuple[Any, dict]]:
        step, length = make_step(config), num_records(config)

        def train(key: Array, scenario: Scenario) -> tuple[Any, dict[str, Array]]:
            return scan_records(step, init_state(key, scenario, config), scenario, length)

        return train

    return make_train


@functools.lru_cache(maxsize=32)
def compiled_segment(
    make_step: Callable[[Any], Step],
    config: Any,
    length: int,
    batched: bool,
    options: tuple[tuple[str, Any], ...],
    mesh: Mesh | None = None,
) -> Callable:
    """Jitted ``segment(state, scenario, active) -> (state, metrics)``: `length` records,
    of which the first `active` (a traced int, so every segment of a run shares one
    program) run and the rest pass the state through with zero metrics; mapped over
    state and scenario when `batched` (`active` shared; per device block on `mesh`).
    Cached like `compiled_train`."""
    step = make_step(config)

    def segment(state: Any, scenario: Scenario, active: Array) -> tuple[Any, dict]:
        def record(carry: tuple[Any, Array], _: None) -> tuple[tuple[Any, Array], dict]:
            s, i = carry
            shapes = jax.eval_shape(step, s, scenario)[1]
            skip = lambda s: (s, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes))  # noqa: E731
            s, m = jax.lax.cond(i < active, lambda s: step(s, scenario), skip, s)
            return (s, i + 1), m

        (state, _), metrics = jax.lax.scan(record, (state, jnp.zeros((), jnp.int32)), None,
                                           length=length)  # fmt: skip
        return state, metrics

    fn = devices.map_stack(segment, (0, 0, None), mesh) if batched else segment
    return jax.jit(fn, compiler_options=dict(options) or None)


def broadcast_scenarios(scenarios: Scenario, n: int) -> Scenario:
    """A stacked scenario with leading axis n: an unbatched one is shared by all n."""
    if scenarios.Phi.ndim == 2:
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), scenarios)
    if scenarios.Phi.shape[0] != n:
        raise ValueError(f"train_many: {n} keys but {scenarios.Phi.shape[0]} scenarios")
    return scenarios


def options_key(compiler_options: dict | None) -> tuple[tuple[str, Any], ...]:
    """Compiler options as a hashable, order-independent cache key."""
    return tuple(sorted((compiler_options or {}).items()))
