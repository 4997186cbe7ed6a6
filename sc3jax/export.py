"""Export a trained actor to a plain ``.npz`` and run it with NumPy alone (paper §III-E).

Only the actor is deployed at the hub (paper §III-E): `export_actor_npz` writes
what the deterministic policy ``a = clip(μ(o), −1, 1)`` (`ppo.policy_action`)
needs, and nothing else (no critic, no ``log_std``, no optimiser state):

    meta/network       "three_path" or "mlp" (0-d unicode array)
    meta/action_dim    K
    meta/hidden        hidden width
    meta/sizes         (3,) observation group sizes (K, n, n(n+1)/2)
    meta/normalize_obs 0-d bool; when true also
    meta/obs_clip      clip of the normalised observation, and
    norm/<group>/mean, norm/<group>/var   the running observation statistics
                       (group in channel, xhat, cov)
    params/<layer path>/kernel|bias   the Flax parameters the actor uses
                       (three_path: path_channel, path_xhat, path_cov, merge,
                       residual/dense_0, residual/dense_1, actor/hidden_0,
                       actor/hidden_1, actor/out; mlp: the actor/... layers)

The file loads with ``np.load(path, allow_pickle=False)``.

`numpy_actor(path)` returns ``act(obs) -> action``: a forward pass written with
NumPy only (float64 arithmetic), where ``obs`` is the three observation groups
of `env.Observation` (an `Observation`, a ``(channel, xhat, cov)`` tuple, or a
dict with those keys), with optional leading batch axes. It matches
`ppo.policy_action` to about 1e-7. This module imports nothing but NumPy at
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

#: The Flax modules of the actor's forward pass, per network (`sc3jax.networks`).
_ACTOR_MODULES = {
    "three_path": ("path_channel", "path_xhat", "path_cov", "merge", "residual", "actor"),
    "mlp": ("actor",),
}


def _flatten(tree: Mapping[str, Any], prefix: str) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, value in tree.items():
        key = f"{prefix}/{name}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, key))
        else:
            out[key] = np.asarray(value)
    return out


def export_actor_npz(state_or_params: Any, config: Any, path: str | Path, obs_stats: Any = None):
    """Write the actor of a `ppo.TrainState` (or of a Flax params pytree) to `path` (.npz).

    With a TrainState the observation statistics are taken from it; with bare
    params pass `obs_stats` (a `ppo.RunningStats`) when ``config.normalize_obs``.
    The state must be a single agent (`checkpoint.seed_state` picks one of a
    seed batch). Returns the path written.
    """
    if hasattr(state_or_params, "opt_state"):  # a TrainState
        params = state_or_params.params
        obs_stats = state_or_params.obs_stats if obs_stats is None else obs_stats
    else:
        params = state_or_params
    p = params["params"]
    if np.ndim(p["log_std"]) != 1:
        raise ValueError("export_actor_npz: batched params; pick one agent (checkpoint.seed_state)")
    network = config.network
    if network not in _ACTOR_MODULES:
        raise ValueError(f"export_actor_npz: unknown network {network!r}")
    K = int(np.shape(p["log_std"])[0])
    arrays: dict[str, np.ndarray] = {}
    for module in _ACTOR_MODULES[network]:
        arrays.update(_flatten(p[module], f"params/{module}"))
    if network == "three_path":
        sizes = [int(np.shape(p[f"path_{g}"]["kernel"])[0]) for g in GROUPS]
    else:
        sizes = [int(np.shape(p["actor"]["hidden_0"]["kernel"])[0]), -1, -1]  # only the total
    meta = {
        "meta/network": np.array(network),
        "meta/action_dim": np.array(K),
        "meta/hidden": np.array(int(config.hidden)),
        "meta/sizes": np.array(sizes),
        "meta/normalize_obs": np.array(bool(config.normalize_obs)),
    }
    if config.normalize_obs:
        if obs_stats is None:
            raise ValueError("export_actor_npz: config.normalize_obs is set, pass the obs_stats")
        meta["meta/obs_clip"] = np.array(float(config.obs_clip))
        for i, g in enumerate(GROUPS):
            arrays[f"norm/{g}/mean"] = np.asarray(obs_stats.mean[i])
            arrays[f"norm/{g}/var"] = np.asarray(obs_stats.var[i])
        if network == "mlp":
            meta["meta/sizes"] = np.array([int(np.size(obs_stats.mean[i])) for i in range(3)])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:  # a file object: np.savez would append ".npz" to a bare name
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
    """Load an actor written by `export_actor_npz`: ``act(obs) -> action`` in [−1, 1]^K.

    NumPy only. `obs`: the groups (channel, xhat, cov), each (..., size); the
    action has shape (..., K), dtype float64.
    """
    with np.load(path, allow_pickle=False) as data:
        d = {k: np.asarray(data[k]) for k in data.files}
    network = str(d["meta/network"])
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
        x = np.tanh(dense("actor/hidden_0", x))
        x = np.tanh(dense("actor/hidden_1", x))
        return dense("actor/out", x)

    def act(obs: Any) -> np.ndarray:
        groups = _groups(obs)
        if norm is not None:  # ppo.RunningStats.normalize
            groups = [
                np.clip((x - m) / np.sqrt(v + 1e-8), -clip, clip)
                for x, (m, v) in zip(groups, norm, strict=True)
            ]
        if network == "three_path":
            paths = [np.tanh(dense(f"path_{g}", x)) for g, x in zip(GROUPS, groups, strict=True)]
            x = np.tanh(dense("merge", np.concatenate(paths, axis=-1)))
            y = np.tanh(dense("residual/dense_0", x))
            x = np.tanh(x + dense("residual/dense_1", y))
        else:
            x = np.concatenate(groups, axis=-1)
        return np.clip(head(x), -1.0, 1.0)

    act.network = network  # type: ignore[attr-defined]
    act.action_dim = int(d["meta/action_dim"])  # type: ignore[attr-defined]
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
    channel = 10 * np.log10(np.maximum(snr, 1e-10)) / 20.0
    return channel, np.asarray(xhat, np.float64), np.sign(Pu) * np.log1p(np.abs(Pu))
