"""Export a trained actor to a plain ``.npz`` and run it with NumPy alone (paper §III-E).

Only the actor is deployed at the hub (paper §III-E): `export_actor_npz` writes
what the deterministic policy of any registered agent needs (PPO: clip(μ(o), −1, 1)
or the schedule mask μ(o) > 0; SAC: tanh(μ(o)); TD3 and APG: the actor's tanh output), and
nothing else (no critic, no ``log_std``, no optimiser state):

    meta/agent         "ppo", "sac", "td3" or "apg" (0-d unicode array)
    meta/network       "three_path" or "mlp"
    meta/trunk         prefix of the three-path layers ("" for PPO, "trunk/" otherwise)
    meta/head          name of the actor head ("actor" for PPO, "head" otherwise)
    meta/output        how the head's output becomes the action: "clip", "mask",
                       "tanh_mean" (first K outputs) or "tanh"
    meta/action_dim    K
    meta/hidden        hidden width
    meta/sizes         (3,) observation group sizes (K, n, n(n+1)/2)
    meta/normalize_obs 0-d bool; when true also
    meta/obs_clip      clip of the normalised observation, and
    norm/<group>/mean, norm/<group>/var   the running observation statistics
                       (group in channel, xhat, cov)
    params/<layer path>/kernel|bias   the Flax parameters the actor uses
                       (three_path: <trunk>path_channel, path_xhat, path_cov,
                       merge, residual/dense_0, residual/dense_1, <head>/hidden_0,
                       <head>/hidden_1, <head>/out; mlp: the actor/... layers)

The file loads with ``np.load(path, allow_pickle=False)``.

`numpy_actor(path)` returns ``act(obs) -> action``: a forward pass written with
NumPy only (float64 arithmetic), where ``obs`` is the three observation groups
of `env.Observation` (an `Observation`, a ``(channel, xhat, cov)`` tuple, or a
dict with those keys), with optional leading batch axes. It matches the agent's
`policy_action` to about 1e-7. This module imports nothing but NumPy at
module level, so on a hub without JAX it can be copied on its own (or loaded
with ``importlib.util.spec_from_file_location``) and used as
``numpy_actor("actor.npz")``; the observation itself is `env.observe`'s
scaling (see `numpy_observation`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

GROUPS = ("channel", "xhat", "cov")

#: The Flax modules of the PPO actor's forward pass, per network (`agents.networks`).
_PPO_MODULES = {
    "three_path": ("path_channel", "path_xhat", "path_cov", "merge", "residual", "actor"),
    "mlp": ("actor",),
}
#: The off-policy actor (`agents.offpolicy.Actor`, also APG's): a three-path trunk and a head.
_OFFPOLICY_MODULES = ("trunk", "head")
#: How each such agent's head output becomes its deterministic action.
_OFFPOLICY_OUTPUT = {"sac": "tanh_mean", "td3": "tanh", "apg": "tanh"}


def _flatten(tree: Mapping[str, Any], prefix: str) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, value in tree.items():
        key = f"{prefix}/{name}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, key))
        else:
            out[key] = np.asarray(value)
    return out


def _ppo_layout(policy_params: Any, config: Any) -> tuple[dict, dict, Any]:
    """(meta, arrays, obs_stats) of a PPO actor."""
    params, obs_stats = policy_params
    p = params["params"]
    if np.ndim(p["log_std"]) != 1:
        raise ValueError("export_actor_npz: batched params; pick one agent (agents.select_agent)")
    network = config.network
    arrays: dict[str, np.ndarray] = {}
    for module in _PPO_MODULES[network]:
        arrays.update(_flatten(p[module], f"params/{module}"))
    if network == "three_path":
        sizes = [int(np.shape(p[f"path_{g}"]["kernel"])[0]) for g in GROUPS]
    else:
        sizes = [int(np.shape(p["actor"]["hidden_0"]["kernel"])[0]), -1, -1]  # only the total
    meta = {"network": network, "trunk": "", "head": "actor", "sizes": sizes,
            "output": "mask" if config.action == "scheduling" else "clip",
            "action_dim": int(np.shape(p["log_std"])[0])}  # fmt: skip
    return meta, arrays, obs_stats if config.normalize_obs else None


def _offpolicy_layout(name: str, actor_params: Any, config: Any) -> tuple[dict, dict, Any]:
    """(meta, arrays, None) of a SAC, TD3 or APG actor."""
    p = actor_params["params"]
    if np.ndim(p["head"]["out"]["bias"]) != 1:
        raise ValueError("export_actor_npz: batched params; pick one agent (agents.select_agent)")
    arrays: dict[str, np.ndarray] = {}
    for module in _OFFPOLICY_MODULES:
        arrays.update(_flatten(p[module], f"params/{module}"))
    outputs = int(np.shape(p["head"]["out"]["bias"])[0])
    output = _OFFPOLICY_OUTPUT[name]
    meta = {"network": "three_path", "trunk": "trunk/", "head": "head", "output": output,
            "sizes": [int(np.shape(p["trunk"][f"path_{g}"]["kernel"])[0]) for g in GROUPS],
            "action_dim": outputs // 2 if output == "tanh_mean" else outputs}  # fmt: skip
    return meta, arrays, None


def export_actor_npz(state: Any, config: Any, path: str | Path) -> Path:
    """Write the deterministic actor of a trained agent to `path` (.npz).

    Args:
      state: one agent's train state (PPO, SAC, TD3 or APG; `agents.select_agent` picks
        one of a seed batch); PPO's and APG's observation statistics are taken from it.
      config: the agent's config.
      path: the file to write (its folder is created).

    Returns:
      The path written.
    """
    from sc3jax import agents  # deferred: `numpy_actor` must load with NumPy alone
    from sc3jax.files import atomic_target

    spec = agents.spec_of(config)
    if spec.reads_scenario(config):
        raise ValueError(f"export: the {spec.name} sensor-token actor is not exportable to "
                         "NumPy (its features need the scenario); deploy it with "
                         "OnlineAllocator")  # fmt: skip
    policy_params = spec.policy_params(state)
    if spec.name == "ppo":
        layout, arrays, obs_stats = _ppo_layout(policy_params, config)
    elif spec.name == "apg":  # (actor params, observation statistics)
        layout, arrays, _ = _offpolicy_layout(spec.name, policy_params[0], config)
        obs_stats = policy_params[1] if config.normalize_obs else None
    else:
        layout, arrays, obs_stats = _offpolicy_layout(spec.name, policy_params, config)
    meta = {f"meta/{k}": np.array(v) for k, v in layout.items()}
    meta["meta/agent"] = np.array(spec.name)
    meta["meta/hidden"] = np.array(int(config.hidden))
    meta["meta/normalize_obs"] = np.array(obs_stats is not None)
    if obs_stats is not None:
        meta["meta/obs_clip"] = np.array(float(config.obs_clip))
        for i, g in enumerate(GROUPS):
            arrays[f"norm/{g}/mean"] = np.asarray(obs_stats.mean[i])
            arrays[f"norm/{g}/var"] = np.asarray(obs_stats.var[i])
        if layout["network"] == "mlp":
            meta["meta/sizes"] = np.array([int(np.size(obs_stats.mean[i])) for i in range(3)])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_target(path) as tmp, open(tmp, "wb") as f:  # a file: savez adds no ".npz"
        np.savez(f, **meta, **arrays)
    return path


def _groups(obs: Any) -> list[np.ndarray]:
    if isinstance(obs, Mapping):
        obs = [obs[g] for g in GROUPS]
    groups = [np.asarray(x, dtype=np.float64) for x in obs]
    if len(groups) != 3:
        raise ValueError(f"numpy_actor: expected the 3 groups {GROUPS}, got {len(groups)}")
    return groups


def numpy_actor(path: str | Path) -> Callable[[Any], np.ndarray]:
    """Load an actor written by `export_actor_npz`: ``act(obs) -> action`` (K,) per obs.

    NumPy only. `obs`: the groups (channel, xhat, cov), each (..., size); the
    action has shape (..., K), dtype float64.
    """
    with np.load(path, allow_pickle=False) as data:
        d = {k: np.asarray(data[k]) for k in data.files}
    network = str(d["meta/network"])
    trunk, head_name, output = (str(d[f"meta/{k}"]) for k in ("trunk", "head", "output"))
    action_dim = int(d["meta/action_dim"])
    normalize = bool(d["meta/normalize_obs"])
    clip = float(d["meta/obs_clip"]) if normalize else 0.0
    W = {k[len("params/") :]: v.astype(np.float64) for k, v in d.items() if k.startswith("params/")}
    norm = [
        (d[f"norm/{g}/mean"].astype(np.float64), d[f"norm/{g}/var"].astype(np.float64))
        for g in GROUPS
    ] if normalize else None  # fmt: skip

    def dense(name: str, x: np.ndarray) -> np.ndarray:
        return x @ W[f"{name}/kernel"] + W[f"{name}/bias"]

    def head(x: np.ndarray) -> np.ndarray:
        x = np.tanh(dense(f"{head_name}/hidden_0", x))
        x = np.tanh(dense(f"{head_name}/hidden_1", x))
        return dense(f"{head_name}/out", x)

    def action(out: np.ndarray) -> np.ndarray:
        if output == "mask":
            return (out > 0).astype(np.float64)
        if output == "tanh_mean":
            return np.tanh(out[..., :action_dim])
        if output == "tanh":
            return np.tanh(out)
        return np.clip(out, -1.0, 1.0)

    def act(obs: Any) -> np.ndarray:
        groups = _groups(obs)
        if norm is not None:  # agents.normalization.RunningStats.normalize
            groups = [
                np.clip((x - m) / np.sqrt(v + 1e-8), -clip, clip)
                for x, (m, v) in zip(groups, norm, strict=True)
            ]
        if network == "three_path":
            paths = [
                np.tanh(dense(f"{trunk}path_{g}", x)) for g, x in zip(GROUPS, groups, strict=True)
            ]
            x = np.tanh(dense(f"{trunk}merge", np.concatenate(paths, axis=-1)))
            y = np.tanh(dense(f"{trunk}residual/dense_0", x))
            x = np.tanh(x + dense(f"{trunk}residual/dense_1", y))
        else:
            x = np.concatenate(groups, axis=-1)
        return action(head(x))

    act.network = network  # type: ignore[attr-defined]
    act.agent = str(d["meta/agent"])  # type: ignore[attr-defined]
    act.action_dim = action_dim  # type: ignore[attr-defined]
    return act


def numpy_observation(
    h2: Any, xhat: Any, P: Any, p: Any, B_max: float, N0: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`env.observe` in NumPy: the groups (channel, xhat, cov) of the hub's observation.

    channel = 10 log10(max(|h|² p K / (B_max N0), 1e-10)) / 20; xhat as is;
    cov = sign(P_u) log(1 + |P_u|) of the row-major upper triangle P_u of P.
    """
    h2, P = np.asarray(h2, np.float64), np.asarray(P, np.float64)
    K = h2.shape[-1]
    snr = h2 * np.asarray(p, np.float64) * K / (B_max * N0)
    iu = np.triu_indices(P.shape[-1])
    Pu = P[..., iu[0], iu[1]]
    # the literals are env.SNR_FLOOR and env.CHANNEL_DB_SCALE: this module imports no JAX
    channel = 10 * np.log10(np.maximum(snr, 1e-10)) / 20.0
    return channel, np.asarray(xhat, np.float64), np.sign(Pu) * np.log1p(np.abs(Pu))
