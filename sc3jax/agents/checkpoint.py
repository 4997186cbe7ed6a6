"""Checkpoints of trained agents, for every registered agent: the train state beside its
config and scenario.

A checkpoint is a directory holding
    state.msgpack   the train state (flax.serialization, msgpack),
    config.json     {"agent": name, "fields": the config's fields},
    scenario.json   the scenario file (same keys as `Scenario.to_json`),
    meta.json       format version and the seed-batch size (0 = one agent).
Loading rebuilds a template state from the agent's `init_state`, config and scenario
and fills it, so a loaded policy acts bit-identically to the saved one. Format 1
(PPO only, config.json holding the fields directly) still loads.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jax
from flax import serialization

from sc3jax.agents.registry import get_agent, num_agents, spec_of
from sc3jax.files import write_atomic
from sc3jax.loop.scenario import Scenario

FORMAT_VERSION = 2
STATE_FILE, CONFIG_FILE, SCENARIO_FILE, META_FILE = (
    "state.msgpack",
    "config.json",
    "scenario.json",
    "meta.json",
)


def save(path: str | Path, state: Any, config: Any, scenario: Scenario) -> Path:
    """Write a checkpoint directory.

    Args:
      path: the directory (created if missing).
      state: any registered agent's train state; it may carry a leading seed axis
        (`train_many` over seeds with one shared, unbatched scenario).
      config: the agent's config.
      scenario: the (unbatched) scenario it was trained on.

    Returns:
      The directory written.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    spec = spec_of(config)
    raw = state.replace(key=jax.random.key_data(state.key))  # typed keys do not serialise
    write_atomic(path / STATE_FILE, serialization.to_bytes(jax.device_get(raw)))
    payload = {"agent": spec.name, "fields": dataclasses.asdict(config)}
    write_atomic(path / CONFIG_FILE, json.dumps(payload, indent=1).encode())
    write_atomic(path / SCENARIO_FILE, json.dumps(scenario.to_dict(), indent=1).encode())
    meta = {"format_version": FORMAT_VERSION, "batch": num_agents(state)}
    write_atomic(path / META_FILE, json.dumps(meta, indent=1).encode())
    return path


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"checkpoint file {path}: unreadable ({err})") from err


def load(path: str | Path) -> tuple[Any, Any, Scenario]:
    """Read a checkpoint written by `save`.

    Returns:
      (state, config, scenario); the agent is the one named in config.json.
    """
    path = Path(path)
    for name in (STATE_FILE, CONFIG_FILE, SCENARIO_FILE, META_FILE):
        if not (path / name).is_file():
            raise ValueError(f"checkpoint {path}: missing {name}")
    meta = _read_json(path / META_FILE)
    version = meta.get("format_version") if isinstance(meta, dict) else None
    if version not in (1, FORMAT_VERSION):
        raise ValueError(f"checkpoint {path}: format_version {version!r}, "
                         f"expected {FORMAT_VERSION}")  # fmt: skip
    stored = _read_json(path / CONFIG_FILE)
    agent, fields = ("ppo", stored) if version == 1 else (stored["agent"], stored["fields"])
    spec = get_agent(agent)
    config = spec.config_type(**fields)
    scenario = Scenario.from_json(path / SCENARIO_FILE)
    key = jax.random.PRNGKey(0)
    if meta["batch"]:
        keys = jax.random.split(key, meta["batch"])
        template = jax.vmap(lambda k: spec.init_state(k, scenario, config))(keys)
    else:
        template = spec.init_state(key, scenario, config)
    template = template.replace(key=jax.random.key_data(template.key))
    state = serialization.from_bytes(template, (path / STATE_FILE).read_bytes())
    return state.replace(key=jax.random.wrap_key_data(state.key)), config, scenario
