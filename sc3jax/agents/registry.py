"""The agent registry and the functions every agent gets from it (model §4, §6).

An agent module builds one `AgentSpec` and registers it. Everything else is
generic over the spec, chosen by the config's type:

    state, metrics = train(key, scenario, config)           # jitted, cached per config
    states, metrics = train_many(keys, scenarios, config)   # over a leading axis (sharded)
    actor = make_actor(state, config)                       # obs -> action
    bound = as_scheme(state, config)                        # a `BoundScheme` for evaluation
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sc3jax import devices
from sc3jax.agents.core import broadcast_scenarios, compiled_train, options_key
from sc3jax.loop.env import Observation
from sc3jax.loop.scenario import Scenario
from sc3jax.loop.wrappers import ActionMap, get_action_map
from sc3jax.schemes.actor import actor_scheme
from sc3jax.schemes.registry import BoundScheme, Scheme

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    """What the generic machinery needs to know of one agent.

    Attributes:
      name: registry name ("ppo", "sac", "td3"), also the checkpoint's agent tag.
      config_type: the agent's frozen config dataclass (its fields are CLI flags).
      presets: named field overrides of the config ("tuned", ...).
      make_train: config -> pure ``train(key, scenario) -> (state, metrics)``
        (`core.scanned_train` of the three below, for every agent).
      init_state: (key, scenario, config) -> a fresh train state (checkpoint templates).
      start_state: (key, scenario, config) -> the state training starts from, where it is
        not `init_state`'s (APG's actor distilled from a planner); jittable.
      make_step: config -> pure ``step(state, scenario) -> (state, metrics)``, one
        metrics record (a PPO update, an off-policy logging cycle).
      num_records: config -> the records of a whole run.
      policy_params: train state -> the pytree the deterministic actor needs.
      policy_action: (policy_params, obs, config) -> deterministic action; where
        `reads_scenario(config)`, (policy_params, obs, config, scenario).
      action_type: config -> the action map's name ("allocation" or "scheduling").
      traceable: the config's float fields that may be traced (`train_many`'s
        `hyperparameters`): used only in arithmetic, never in Python control flow.
      default_preset: the preset `sc3jax train --algo NAME` uses when none is given
        ("" for the config's defaults).
      preset_for: scenario -> the preset measured best there, which `sc3jax train`
        uses instead of `default_preset` when none is given (None: `default_preset`
        for every scenario).
      challengers_for: scenario -> presets `sc3jax train` trains beside that one when
        none is given, keeping one only where it beats it on validation episodes
        (`evaluation.selection`; None or () for none).
      reads_scenario: config -> whether the actor also reads the scenario it allocates
        in (the sensor-token network, model §6.4, which serves any number of sensors).
      reads_key: config -> whether the actor also takes the cycle's scheme key (keyword
        `key`, None where the caller has none; APG's prior with prior_key "scheme").
    """

    name: str
    config_type: type
    presets: Mapping[str, Mapping[str, Any]]
    make_train: Callable[[Any], Callable[[Array, Scenario], tuple[Any, dict]]]
    init_state: Callable[[Array, Scenario, Any], Any]
    make_step: Callable[[Any], Callable[[Any, Scenario], tuple[Any, dict]]]
    num_records: Callable[[Any], int]
    policy_params: Callable[[Any], Any]
    policy_action: Callable[[Any, Observation, Any], Array]
    action_type: Callable[[Any], str] = lambda config: "allocation"  # noqa: E731
    traceable: tuple[str, ...] = ()
    default_preset: str = ""
    preset_for: Callable[[Scenario], str] | None = None
    challengers_for: Callable[[Scenario], tuple[str, ...]] | None = None
    start_state: Callable[[Array, Scenario, Any], Any] | None = None
    reads_scenario: Callable[[Any], bool] = lambda config: False  # noqa: E731
    reads_key: Callable[[Any], bool] = lambda config: False  # noqa: E731

    def default_preset_for(self, scenario: Scenario | None) -> str:
        """The preset to use when none is named: `preset_for(scenario)` where the agent
        has one and the scenario is known, else `default_preset`."""
        if self.preset_for is None or scenario is None:
            return self.default_preset
        return self.preset_for(scenario)

    def default_candidates_for(self, scenario: Scenario | None) -> tuple[str, ...]:
        """The presets to train when none is named: `default_preset_for(scenario)` first
        (the primary), then `challengers_for(scenario)` where the agent has one."""
        primary = self.default_preset_for(scenario)
        if self.challengers_for is None or scenario is None:
            return (primary,)
        return (primary, *self.challengers_for(scenario))

    def act(
        self,
        params: Any,
        obs: Observation,
        config: Any,
        scenario: Scenario | None,
        key: Array | None = None,
    ) -> Array:
        """`policy_action`, given the scenario and the cycle's key where the actor reads
        them (the key may be None: `make_actor`'s actor has none)."""
        if not self.reads_scenario(config):
            return self.policy_action(params, obs, config)
        if scenario is None:
            raise ValueError(f"{self.name}: this actor reads the scenario; pass scenario=")
        if self.reads_key(config):
            return self.policy_action(params, obs, config, scenario, key=key)
        return self.policy_action(params, obs, config, scenario)

    def first_state(self, key: Array, scenario: Scenario, config: Any) -> Any:
        """`start_state`, or `init_state` for agents without one."""
        return (self.start_state or self.init_state)(key, scenario, config)


AGENTS: dict[str, AgentSpec] = {}
#: The agent `sc3jax train` and `sc3jax sweep` train unless told otherwise: the best
#: learned allocator measured (README "Results", experiments/best_learned.py).
DEFAULT_AGENT = "apg"


def register_agent(spec: AgentSpec) -> AgentSpec:
    """Add `spec` to the registry (names and config types are unique)."""
    if spec.name in AGENTS or any(s.config_type is spec.config_type for s in AGENTS.values()):
        raise ValueError(f"agent: {spec.name!r} is registered already")
    AGENTS[spec.name] = spec
    return spec


def get_agent(name: str) -> AgentSpec:
    """The agent registered under `name`; unknown names raise a `ValueError` listing them."""
    try:
        return AGENTS[name]
    except KeyError:
        raise ValueError(f"algo: unknown agent {name!r}; known agents are {list(AGENTS)}") from None


def default_agent_for(preset: str | None) -> str:
    """The agent to train when only a preset (or nothing) is named: `DEFAULT_AGENT`,
    unless it lacks that preset, then the first registered agent that has it
    ("paper" → "ppo", the paper's agent)."""
    if not preset or preset in get_agent(DEFAULT_AGENT).presets:
        return DEFAULT_AGENT
    for spec in AGENTS.values():
        if preset in spec.presets:
            return spec.name
    raise ValueError(f"preset: no agent has preset {preset!r}")


def spec_of(config: Any) -> AgentSpec:
    """The agent whose config type `config` is."""
    for spec in AGENTS.values():
        if type(config) is spec.config_type:
            return spec
    raise TypeError(f"no registered agent has config type {type(config).__name__}")


def make_config(name: str, preset: str = "", **fields: Any) -> Any:
    """Config of agent `name`: its defaults, then preset `preset` (if any), then `fields`."""
    spec = get_agent(name)
    if preset and preset not in spec.presets:
        raise ValueError(f"preset: agent {name!r} has presets {list(spec.presets)}, got {preset!r}")
    return spec.config_type(**{**(spec.presets[preset] if preset else {}), **fields})


def train(
    key: Array, scenario: Scenario, config: Any, compiler_options: dict | None = None
) -> tuple[Any, dict[str, Array]]:
    """Train one agent: ``make_train(config)(key, scenario)`` under `jit`.

    Args:
      key: PRNG key (typed or legacy).
      scenario: an unbatched scenario.
      config: any registered agent's config (it picks the agent).
      compiler_options: passed to XLA (e.g. `core.FAST_COMPILE`).

    Returns:
      (train state, metrics): metrics are (num_records,) arrays (see the agent's
      `make_train`). Compiled once per config, shapes and options.
    """
    fn = compiled_train(spec_of(config).make_train, config, False, options_key(compiler_options))
    return fn(key, scenario)


def train_many(
    keys: Array,
    scenarios: Scenario,
    config: Any,
    compiler_options: dict | None = None,
    hyperparameters: Mapping[str, Any] | None = None,
) -> tuple[Any, dict[str, Array]]:
    """Train len(keys) agents in one program: `train` mapped over the leading axis.

    Args:
      keys: (n,) keys.
      scenarios: a `scenario.stack` of n scenarios, or one unbatched scenario shared by all.
      config: any registered agent's config.
      compiler_options: passed to XLA.
      hyperparameters: {field: (n,) values} of the agent's `traceable` float fields
        (learning rate, clip, γ, ...), one value per agent: traced, so a grid of
        hyperparameters × seeds is one compilation; every value is checked as the
        config checks it, first.

    Returns:
      (train states, metrics), each with the leading axis n.

    Called eagerly, the leading axis is sharded over every visible device
    (`sc3jax.devices`; padded to a multiple of the device count with copies of the last
    agent, which are dropped), and each device maps its own block of agents
    (`devices.map_blocks`: a block of one runs unbatched, as `train` does); inside a
    caller's jit, the caller places it (`devices.map_leading`).
    """
    n = keys.shape[0]
    scenarios = broadcast_scenarios(scenarios, n)
    spec = spec_of(config)
    values = _checked_hyperparameters(spec, config, hyperparameters or {}, n)
    base = dataclasses.replace(config, **{name: _field_default(config, name) for name in values})
    dtype = scenarios.P1.dtype
    inputs = (keys, scenarios, {k: jnp.asarray(v, dtype) for k, v in values.items()})
    inputs = inputs if values else inputs[:2]
    traced = isinstance(keys, jax.core.Tracer)  # inside the caller's jit, which places them
    mesh = None if traced else devices.batch_mesh()
    options = options_key(compiler_options)
    fn = compiled_train(spec.make_train, base, True, options, tuple(sorted(values)), mesh)
    if traced:
        return fn(*inputs)
    return devices.first(fn(*devices.spread(inputs, mesh)), n)


def _field_default(config: Any, name: str) -> Any:
    return {f.name: f.default for f in dataclasses.fields(config)}[name]


def _checked_hyperparameters(
    spec: AgentSpec, config: Any, hyperparameters: Mapping[str, Any], n: int
) -> dict[str, Any]:
    """The traced values, (n,) each; names outside `spec.traceable`, a wrong
    length or a value the config refuses raise a ValueError naming the field."""
    out = {}
    for name, given in hyperparameters.items():
        if name not in spec.traceable:
            raise ValueError(f"hyperparameters: {name!r} is not a traceable setting of agent "
                             f"{spec.name!r}; those are {list(spec.traceable)}")  # fmt: skip
        if np.shape(given) != (n,):
            raise ValueError(f"hyperparameters: {name} needs {n} values (one per key), "
                             f"got shape {np.shape(given)}")  # fmt: skip
        if not isinstance(given, jax.core.Tracer):  # traced ones: checked by the caller
            for value in np.asarray(given, dtype=np.float64).tolist():
                dataclasses.replace(config, **{name: value})  # the config's own checks
        out[name] = given
    return out


def make_actor(
    state: Any, config: Any, scenario: Scenario | None = None
) -> Callable[[Observation], Array]:
    """The trained agent's deterministic actor obs -> action (normalisation included);
    `scenario` is the one it allocates in, needed where the actor reads it (the
    sensor-token network, which then serves that scenario's number of sensors)."""
    spec = spec_of(config)
    params = spec.policy_params(state)
    if spec.reads_scenario(config) and scenario is None:
        raise ValueError(f"make_actor: this {spec.name} actor reads the scenario; pass scenario=")
    return lambda obs: spec.act(params, obs, config, scenario)


@dataclasses.dataclass(frozen=True)
class AgentPolicy:
    """The scheme factory of one agent config: ``AgentPolicy(config)(policy_params)`` is
    the `drl` (or `scheduling`) scheme of those parameters (model §3.6–3.7). Hashable."""

    config: Any

    def __call__(self, params: Any) -> Scheme:
        spec = spec_of(self.config)

        def actor(obs: Observation, scenario: Scenario, key: Array) -> Array:
            return spec.act(params, obs, self.config, scenario, key)

        return actor_scheme(actor, spec.action_type(self.config), reads_scenario=True,
                            reads_key=True)  # fmt: skip


def as_scheme(state: Any, config: Any, name: str = "drl") -> BoundScheme:
    """A trained agent as a `BoundScheme` (deterministic actor, model §3.6): pass it to
    `sc3jax.evaluation.evaluate`; agents of one config share one compiled evaluation."""
    return BoundScheme(AgentPolicy(config), spec_of(config).policy_params(state), name)


def seed_schemes(state: Any, config: Any, name: str = "drl") -> tuple[BoundScheme, ...]:
    """Every agent of a train state as a `BoundScheme`: one, named `name`, for a single
    agent; one per seed, named `<name>_seed<i>`, for a seed batch (`train_many`)."""
    count = num_agents(state)
    if not count:
        return (as_scheme(state, config, name),)
    return tuple(as_scheme(select_agent(state, i), config, f"{name}_seed{i}")
                 for i in range(count))  # fmt: skip


def action_map_of(config: Any) -> ActionMap:
    """The action map (model §1.2) of the agent that `config` configures."""
    return get_action_map(spec_of(config).action_type(config))


def agent_scheme(state: Any, config: Any) -> Scheme:
    """The trained agent as a plain `Scheme` (key, EnvState, scenario) -> B."""
    return as_scheme(state, config).scheme


def num_agents(state: Any) -> int:
    """0 for one agent's train state, n for a seed batch from `train_many`."""
    return int(state.key.shape[0]) if state.key.ndim == 1 else 0


def select_agent(state: Any, index: int) -> Any:
    """The `index`-th agent of a seed-batched train state."""
    return jax.tree.map(lambda a: a[index], state)
