"""Checkpoints of trained agents, for every registered agent: the train state beside its
config and scenario.

A checkpoint is a directory holding
    state.msgpack   the train state (flax.serialization, msgpack),
    config.json     {"agent": name, "fields": the config's fields},
    scenario.json   the scenario file (same keys as `Scenario.to_json`),
    meta.json       format version, the seed-batch size (0 = one agent), the SHA-256 of
                    each other file and the versions that wrote them.
Loading checks every file against its hash, rebuilds a template state from the agent's
`init_state`, config and scenario, fills it and checks every array's shape against the
template (a config that no longer matches the saved parameters is refused), so a loaded
policy acts bit-identically to the saved one; a checkpoint written by other package
versions loads with a warning. Formats 1 (PPO only, config.json holding the fields
directly) and 2 (no hashes) still load.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization

from sc3jax.agents.registry import get_agent, num_agents, spec_of
from sc3jax.files import versions, write_atomic
from sc3jax.loop.scenario import Scenario

FORMAT_VERSION = 3
STATE_FILE, CONFIG_FILE, SCENARIO_FILE, META_FILE = (
    "state.msgpack",
    "config.json",
    "scenario.json",
    "meta.json",
)


def with_raw_key(state: Any) -> Any:
    """The train state with its typed PRNG key as raw key data (typed keys do not
    serialise, here nor in orbax)."""
    return state.replace(key=jax.random.key_data(state.key))


def with_typed_key(raw: Any) -> Any:
    """The inverse of `with_raw_key`."""
    return raw.replace(key=jax.random.wrap_key_data(raw.key))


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
    raw = with_raw_key(state)
    payload = {"agent": spec.name, "fields": dataclasses.asdict(config)}
    contents = {
        STATE_FILE: serialization.to_bytes(jax.device_get(raw)),
        CONFIG_FILE: json.dumps(payload, indent=1).encode(),
        SCENARIO_FILE: json.dumps(scenario.to_dict(), indent=1).encode(),
    }
    for name, data in contents.items():
        write_atomic(path / name, data)
    meta = {"format_version": FORMAT_VERSION, "batch": num_agents(state),
            "sha256": {name: _sha256(data) for name, data in contents.items()},
            "versions": versions()}  # fmt: skip
    write_atomic(path / META_FILE, json.dumps(meta, indent=1).encode())  # last: marks complete
    return path


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _check_hashes(path: Path, meta: dict) -> None:
    """Every file against the hash meta.json records (format 3); refuses naming the file."""
    for name, digest in meta.get("sha256", {}).items():
        if _sha256((path / name).read_bytes()) != digest:
            raise ValueError(f"checkpoint file {path / name}: its contents do not match the "
                             "SHA-256 in meta.json (changed or corrupted)")  # fmt: skip
    written_by = meta.get("versions")
    if written_by is not None and written_by != versions():
        changed = {k: v for k, v in written_by.items() if versions().get(k) != v}
        warnings.warn(f"checkpoint {path}: written by other versions {changed}", stacklevel=3)


def _check_shapes(path: Path, template: Any, state: Any) -> None:
    """The loaded arrays have the template's shapes (the config's network and batch)."""
    want = jax.tree_util.tree_flatten_with_path(template)[0]
    got = jax.tree.leaves(state)
    for (where, expected), loaded in zip(want, got, strict=True):
        if np.shape(loaded) != np.shape(expected):
            raise ValueError(
                f"checkpoint file {path / STATE_FILE}: {jax.tree_util.keystr(where)} has shape "
                f"{np.shape(loaded)}, but config.json gives {np.shape(expected)}"
            )


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"checkpoint file {path}: unreadable ({err})") from err


def _template(spec: Any, scenario: Scenario, *, config: Any, batch: int) -> Any:
    """A fresh train state (a batch of `batch` when > 0) with a raw key: only its structure
    and shapes are used (`load` traces it under `jax.eval_shape`; run op by op, a token
    network's initialisation took seconds)."""
    key = jax.random.PRNGKey(0)
    if batch:
        keys = jax.random.split(key, batch)
        return with_raw_key(jax.vmap(lambda k: spec.init_state(k, scenario, config))(keys))
    return with_raw_key(spec.init_state(key, scenario, config))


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
    if version not in (1, 2, FORMAT_VERSION):
        raise ValueError(f"checkpoint {path}: format_version {version!r}, "
                         f"expected {FORMAT_VERSION}")  # fmt: skip
    _check_hashes(path, meta)
    stored = _read_json(path / CONFIG_FILE)
    try:
        agent, fields = ("ppo", stored) if version == 1 else (stored["agent"], stored["fields"])
        spec = get_agent(agent)
        config = spec.config_type(**fields)
    except (KeyError, TypeError) as err:
        raise ValueError(f"checkpoint file {path / CONFIG_FILE}: not an agent config "
                         f"({err!r})") from err  # fmt: skip
    scenario = Scenario.from_json(path / SCENARIO_FILE)
    template = jax.eval_shape(functools.partial(_template, spec, config=config,
                                                batch=int(meta["batch"])), scenario)  # fmt: skip
    try:
        state = serialization.from_bytes(template, (path / STATE_FILE).read_bytes())
    except Exception as err:  # msgpack and flax raise many types for malformed bytes
        raise ValueError(f"checkpoint file {path / STATE_FILE}: unreadable ({err!r})") from err
    _check_shapes(path, template, state)
    return with_typed_key(state), config, scenario
