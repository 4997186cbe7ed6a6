"""Checkpoints of trained agents: the train state beside its config and scenario.

A checkpoint is a directory holding
    state.msgpack   the `ppo.TrainState` (flax.serialization, msgpack),
    config.json     the `PPOConfig` fields,
    scenario.json   the scenario file (same keys as `Scenario.to_json`),
    meta.json       format version and the seed-batch size (0 = one agent).
Loading rebuilds a template state from config and scenario and fills it, so a
loaded policy acts bit-identically to the saved one.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
from flax import serialization

from sc3jax import ppo
from sc3jax.scenario import Scenario

FORMAT_VERSION = 1


def save(
    path: str | Path, state: ppo.TrainState, config: ppo.PPOConfig, scenario: Scenario
) -> Path:
    """Write a checkpoint directory; `state` may carry a leading seed axis (train_many
    over seeds with one shared, unbatched scenario)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    batch = int(state.update.shape[0]) if state.update.ndim == 1 else 0
    raw = state.replace(key=jax.random.key_data(state.key))  # typed keys do not serialise
    (path / "state.msgpack").write_bytes(serialization.to_bytes(jax.device_get(raw)))
    (path / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=1))
    scenario.to_json(path / "scenario.json")
    meta = {"format_version": FORMAT_VERSION, "batch": batch}
    (path / "meta.json").write_text(json.dumps(meta, indent=1))
    return path


def load(path: str | Path) -> tuple[ppo.TrainState, ppo.PPOConfig, Scenario]:
    """Read a checkpoint written by `save`; returns (state, config, scenario)."""
    path = Path(path)
    for name in ("state.msgpack", "config.json", "scenario.json", "meta.json"):
        if not (path / name).exists():
            raise ValueError(f"checkpoint {path}: missing {name}")
    meta = json.loads((path / "meta.json").read_text())
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"checkpoint {path}: format_version {meta.get('format_version')!r}, "
                         f"expected {FORMAT_VERSION}")  # fmt: skip
    config = ppo.PPOConfig(**json.loads((path / "config.json").read_text()))
    scenario = Scenario.from_json(path / "scenario.json")
    key = jax.random.PRNGKey(0)
    if meta["batch"]:
        keys = jax.random.split(key, meta["batch"])
        template = jax.vmap(lambda k: ppo.init_state(k, scenario, config))(keys)
    else:
        template = ppo.init_state(key, scenario, config)
    template = template.replace(key=jax.random.key_data(template.key))
    state = serialization.from_bytes(template, (path / "state.msgpack").read_bytes())
    return state.replace(key=jax.random.wrap_key_data(state.key)), config, scenario


def seed_state(state: ppo.TrainState, i: int) -> ppo.TrainState:
    """The i-th agent of a seed-batched train state."""
    return jax.tree.map(lambda a: a[i], state)
