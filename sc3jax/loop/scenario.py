"""The scenario: every fixed quantity of one SC3 loop (model §1, §2), as a pytree.

A `Scenario` is a `flax.struct` dataclass: its array fields are pytree leaves
(so a stack of scenarios vmaps), while `horizon`, `unstable_steps` and
`signal_variance` are static (they shape the compiled program). The LQR
quantities G, S, M are derived from (Φ, Γ, Q, R) by the JAX Riccati solver,
never given by hand: build scenarios with `make_scenario`, `paper_scenario`,
`Scenario.from_json` or `Scenario.replace_system`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sc3jax.loop import channel, control

SIGNAL_VARIANCE_MODES = ("innovation", "second_moment")
#: Longest episode a scenario may ask for (cycles): per-cycle arrays of every evaluated
#: episode are held in memory, so a larger horizon is refused up front.
MAX_HORIZON = 100_000

#: Keys of the scenario file (SI units, arrays as nested lists), model §1.
JSON_KEYS = (
    "Phi Gamma V Q R C sigma_w2 g p N0 T eps rho B_max P1 "
    "horizon cost_threshold unstable_steps signal_variance"
).split()
_STATIC_KEYS = ("horizon", "unstable_steps", "signal_variance")
_ARRAY_KEYS = tuple(k for k in JSON_KEYS if k not in _STATIC_KEYS)

# Paper system (eq. simuA).
PHI1 = np.array(
    [
        [0.12, 0.63, -0.52, 0.33],
        [0.26, -1.28, 1.57, 1.13],
        [-1.77, -0.30, 0.77, 0.25],
        [-0.16, 0.20, -0.58, 0.56],
    ]
)
GAMMA1 = np.array(
    [
        [0.66, -0.58, 0.03, -0.20],
        [2.61, -0.91, 0.87, -0.07],
        [-0.64, -1.12, -0.19, 0.61],
        [0.93, 0.58, -1.18, -1.21],
    ]
)
V1 = np.array(
    [
        [4.94, -0.10, 1.29, 0.35],
        [-0.10, 5.55, 2.07, 0.31],
        [1.29, 2.07, 2.02, 1.43],
        [0.35, 0.31, 1.43, 3.10],
    ]
)
PHI2 = np.diag([1.5, 1.5, 1.5, 1.5])
PHI3 = np.array(
    [
        [1.2, 0.63, 0.0, 0.0],
        [0.26, -1.28, 0.0, 0.0],
        [0.0, 0.0, 1.5, 0.0],
        [0.0, 0.0, 0.0, 1.5],
    ]
)
_lqr = jax.jit(control.lqr)  # compiled once per shape: scenario construction stays cheap
SYSTEMS = ("paper", "phi2", "phi3", "decoupled", "k10")
#: Spectral radius the random K = n = 10 system is scaled to (see `paper_scenario`).
K10_SPECTRAL_RADIUS = 1.1


@struct.dataclass
class Scenario:
    """One SC3 loop (model §1). Arrays in SI units; shapes with n states, m inputs, K sensors."""

    Phi: jax.Array  # (n, n) state transition
    Gamma: jax.Array  # (n, m) input matrix
    V: jax.Array  # (n, n) process-noise covariance
    Q: jax.Array  # (n, n) LQR state weight
    R: jax.Array  # (m, m) LQR input weight
    C: jax.Array  # (K, n) sensor rows c_k^T
    sigma_w2: jax.Array  # (K,) sensing-noise variances
    g: jax.Array  # (K,) large-scale channel gains (linear)
    p: jax.Array  # (K,) transmit powers, W
    N0: jax.Array  # () noise PSD, W/Hz
    T: jax.Array  # () transmission time, s
    eps: jax.Array  # () packet error probability
    rho: jax.Array  # () information-utilisation ratio
    B_max: jax.Array  # () bandwidth budget, Hz
    P1: jax.Array  # (n, n) initial-state covariance
    cost_threshold: jax.Array  # () early-termination threshold on c_t
    G: jax.Array  # (m, n) derived LQR gain
    S: jax.Array  # (n, n) derived Riccati solution
    M: jax.Array  # (n, n) derived G^T (R + Γ^T S Γ) G
    horizon: int = struct.field(pytree_node=False, default=40)
    unstable_steps: int = struct.field(pytree_node=False, default=3)
    signal_variance: str = struct.field(pytree_node=False, default="innovation")

    @property
    def num_sensors(self) -> int:
        return self.C.shape[-2]

    @property
    def num_states(self) -> int:
        return self.Phi.shape[-1]

    @property
    def num_inputs(self) -> int:
        return self.Gamma.shape[-1]

    def replace_system(self, **fields: Any) -> Scenario:
        """`replace` that re-derives G, S, M; jittable (no validation: use `make_scenario`
        for checked construction)."""
        new = self.replace(**fields)
        G, S, M = control.lqr(new.Phi, new.Gamma, new.Q, new.R)
        return new.replace(G=G, S=S, M=M)

    def to_dict(self) -> dict[str, Any]:
        """The scenario-file dictionary (JSON_KEYS; arrays as nested lists, SI units).

        Only for an unbatched scenario."""
        out: dict[str, Any] = {}
        for key in JSON_KEYS:
            value = getattr(self, key)
            out[key] = value if key in _STATIC_KEYS else np.asarray(value, np.float64).tolist()
        return out

    def to_json(self, path: str | Path) -> None:
        """Write the scenario file (`to_dict`) to `path`, atomically (temporary file, then
        rename)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=1))
        tmp.replace(path)

    @classmethod
    def from_dict(cls, data: dict[str, Any], dtype: Any = None) -> Scenario:
        """The validated scenario of a scenario-file dictionary (every key of `JSON_KEYS`)."""
        if not isinstance(data, dict):
            raise ValueError("scenario: expected a JSON object with keys " + ", ".join(JSON_KEYS))
        unknown = sorted(set(data) - set(JSON_KEYS))
        if unknown:
            raise ValueError(f"scenario: unknown keys {unknown}; allowed keys are {JSON_KEYS}")
        missing = [k for k in JSON_KEYS if k not in data]
        if missing:
            raise ValueError(f"scenario: missing keys {missing}")
        return make_scenario(**data, dtype=dtype)

    @classmethod
    def from_json(cls, path: str | Path, dtype: Any = None) -> Scenario:
        """Read and validate a scenario file written by `to_json` (or by hand)."""
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise ValueError(f"scenario file {path}: not valid JSON ({err})") from err
        except UnicodeDecodeError as err:
            raise ValueError(f"scenario file {path}: not UTF-8 text ({err.reason})") from err
        except OSError as err:
            raise ValueError(f"scenario file {path}: cannot read it ({err.strerror})") from err
        if not isinstance(data, dict):
            raise ValueError(f"scenario file {path}: expected a JSON object of scenario fields")
        return cls.from_dict(data, dtype=dtype)


def _not_a_number(value: Any) -> Any:
    """The first boolean or string inside `value` (nested lists/arrays), else None: JSON
    ``true`` or ``"50000"`` must not pass as numbers."""
    if isinstance(value, (bool, np.bool_, str, bytes)):
        return value
    if isinstance(value, (list, tuple)):
        return next((bad for v in value if (bad := _not_a_number(v)) is not None), None)
    kind = getattr(getattr(value, "dtype", None), "kind", "f")
    if kind == "O":
        return _not_a_number(np.asarray(value).tolist())
    return value if kind in "bUS" else None


def _as_array(name: str, value: Any, ndim: int) -> np.ndarray:
    bad = _not_a_number(value)
    if bad is not None:
        raise ValueError(f"{name}: expected numbers, got {bad!r} ({type(bad).__name__})")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected a numeric array, got {value!r}") from err
    if arr.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim}-D array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite")
    return arr


def _check_psd(name: str, A: np.ndarray, strict: bool) -> None:
    if not np.allclose(A, A.T, rtol=1e-9, atol=1e-12):
        raise ValueError(f"{name}: must be symmetric")
    low = np.linalg.eigvalsh(A).min()
    tol = 1e-12 * max(1.0, np.abs(A).max())
    if (strict and low <= tol) or (not strict and low < -tol):
        kind = "positive definite" if strict else "positive semidefinite"
        raise ValueError(f"{name}: must be {kind} (smallest eigenvalue {low:.3g})")


def _check_stabilisable(Phi: np.ndarray, Gamma: np.ndarray) -> None:
    """PBH test: rank [λI − Φ, Γ] = n for every eigenvalue |λ| ≥ 1."""
    n = Phi.shape[0]
    for lam in np.linalg.eigvals(Phi):
        if abs(lam) >= 1 - 1e-12:
            pbh = np.hstack([lam * np.eye(n) - Phi, Gamma.astype(complex)])
            if np.linalg.matrix_rank(pbh, tol=1e-9 * max(1.0, abs(lam))) < n:
                raise ValueError(
                    f"Phi, Gamma: (Phi, Gamma) is not stabilisable (mode {lam:.4g} is "
                    "uncontrollable and not strictly inside the unit circle)"
                )


def validate(**f: Any) -> dict[str, Any]:
    """Check every scenario field (model §1, §2) on the host; return float64 arrays.

    Raises `ValueError` naming the field and the allowed range.
    """
    out: dict[str, Any] = {}
    for name in ("Phi", "Gamma", "V", "Q", "R", "C", "P1"):
        out[name] = _as_array(name, f[name], 2)
    for name in ("sigma_w2", "g", "p"):
        out[name] = _as_array(name, f[name], 1)
    for name in ("N0", "T", "eps", "rho", "B_max", "cost_threshold"):
        out[name] = _as_array(name, f[name], 0)
    n, m, K = out["Phi"].shape[0], out["Gamma"].shape[1], out["C"].shape[0]
    shapes = {
        "Phi": (n, n),
        "Gamma": (n, m),
        "V": (n, n),
        "Q": (n, n),
        "R": (m, m),
        "C": (K, n),
        "P1": (n, n),
        "sigma_w2": (K,),
        "g": (K,),
        "p": (K,),
    }
    for name, shape in shapes.items():
        if out[name].shape != shape:
            raise ValueError(
                f"{name}: shape {out[name].shape} does not agree with n={n}, m={m}, K={K}; "
                f"expected {shape}"
            )
    _check_psd("V", out["V"], strict=False)
    _check_psd("P1", out["P1"], strict=False)
    _check_psd("Q", out["Q"], strict=True)
    _check_psd("R", out["R"], strict=True)
    _check_stabilisable(out["Phi"], out["Gamma"])
    positive = ("B_max", "N0", "T", "g", "p", "cost_threshold")
    for name in positive:
        if np.any(out[name] <= 0):
            raise ValueError(f"{name}: must be > 0, got {out[name]}")
    if np.any(out["sigma_w2"] < 0):
        raise ValueError(f"sigma_w2: must be >= 0, got {out['sigma_w2']}")
    if not 0 < out["rho"] <= 1:
        raise ValueError(f"rho: must lie in (0, 1], got {out['rho']}")
    if not 0 < out["eps"] < 1:
        raise ValueError(f"eps: must lie in (0, 1), got {out['eps']}")
    for name, high in (("horizon", MAX_HORIZON), ("unstable_steps", MAX_HORIZON)):
        value = f[name]
        if (isinstance(value, bool) or not isinstance(value, (int, np.integer))
                or not 1 <= value <= high):  # fmt: skip
            raise ValueError(f"{name}: must be an integer in [1, {high}], got {value!r}")
        out[name] = int(value)
    if f["signal_variance"] not in SIGNAL_VARIANCE_MODES:
        raise ValueError(
            f"signal_variance: must be one of {SIGNAL_VARIANCE_MODES}, got {f['signal_variance']!r}"
        )
    out["signal_variance"] = f["signal_variance"]
    return out


def _check_representable(name: str, value: np.ndarray, dtype: Any) -> None:
    """Refuse a value that the compute dtype cannot hold: a nonzero magnitude below the
    smallest normal number (it would flush to 0, e.g. B_max = 1e-300 in float32) or above
    the largest (inf)."""
    info = jnp.finfo(dtype)
    magnitude = np.abs(value)
    bad = magnitude[(magnitude > 0) & ((magnitude < info.tiny) | (magnitude > info.max))]
    if bad.size:
        raise ValueError(
            f"{name}: {bad.flat[0]:.3g} is not representable in {np.dtype(dtype)} "
            f"(nonzero magnitudes must lie in [{info.tiny:.3g}, {info.max:.3g}])"
        )


def make_scenario(dtype: Any = None, **fields: Any) -> Scenario:
    """Validated `Scenario` from the model §1 fields (see `JSON_KEYS`); G, S, M derived.

    Args:
      dtype: array dtype; defaults to JAX's default float (float32 unless x64 is on).
      **fields: every key of `JSON_KEYS` (SI units); `horizon` (40), `cost_threshold`
        (100), `unstable_steps` (3) and `signal_variance` ("innovation") may be omitted.

    Returns:
      The scenario, with G, S, M from the JAX Riccati solver (model §1.7).

    Raises:
      ValueError: a field is missing, unknown, of the wrong shape or out of range (the
        message names the field and the allowed range; model §2).
    """
    fields = {
        "horizon": 40,
        "cost_threshold": 100.0,
        "unstable_steps": 3,
        "signal_variance": "innovation",
        **fields,
    }
    missing = [k for k in JSON_KEYS if k not in fields]
    if missing:
        raise ValueError(f"scenario: missing fields {missing}")
    unknown = sorted(set(fields) - set(JSON_KEYS))
    if unknown:
        raise ValueError(f"scenario: unknown fields {unknown}; allowed are {JSON_KEYS}")
    checked = validate(**fields)
    dtype = dtype or jnp.zeros(()).dtype
    for name in _ARRAY_KEYS:
        _check_representable(name, checked[name], dtype)
    arrays = {k: jnp.asarray(checked[k], dtype=dtype) for k in _ARRAY_KEYS}
    G, S, M = _lqr(arrays["Phi"], arrays["Gamma"], arrays["Q"], arrays["R"])
    return Scenario(**arrays, G=G, S=S, M=M, **{k: checked[k] for k in _STATIC_KEYS})


def _random_psd(rng: np.random.Generator, n: int) -> np.ndarray:
    H = rng.standard_normal((n, n))
    return H.T @ H


def paper_scenario(
    scenario_seed: int = 0,
    system: str = "paper",
    dtype: Any = None,
    num_sensors: int | None = None,
    num_states: int | None = None,
    **overrides: Any,
) -> Scenario:
    """The paper's default scenario (§IV-A, model §2), or one of its other systems.

    Sensor positions (uniform by area in a 5 km disc, hub 100 m up) and
    P1 = H^T H are drawn from `scenario_seed` with NumPy, in that order.

    `system`:
      - "paper": Φ, Γ, V of eq. (simuA), K = n = m = 4.
      - "phi2": Φ2 = diag(1.5, 1.5, 1.5, 1.5), Γ, V of the paper.
      - "phi3": the block-diagonal Φ3 of §IV-D, Γ, V of the paper.
      - "decoupled": Φ = diag(1.5, ...) (override Phi for Φ_11 sweeps), Γ = V = I.
      - "k10": K = n = m = 10, Φ with N(0,1) entries scaled to spectral radius
        `K10_SPECTRAL_RADIUS` = 1.1 (mildly unstable, so that every swept
        bandwidth matters but the loop stays stabilisable), Γ = C = V = I.

    With `num_sensors` = K sensors (default: one per state), sensor k observes state
    k mod n (C = rows e_{k mod n}; K = n gives C = I) from its own position in the same
    disc, with the paper's σ_w² and p; `num_states` = n sizes the random "k10" system
    (model §2.3). The default draws are unchanged by either.

    Args:
      scenario_seed: NumPy seed of the sensor positions and P1 (and of Φ for "k10").
      system: one of `SYSTEMS` (above).
      dtype: array dtype (default: JAX's default float).
      num_sensors: K ≥ 1 (default n).
      num_states: n ≥ 1 of the "k10" system (default 10; the others have n = 4).
      **overrides: any scenario field (e.g. ``B_max=40e3``), validated like the rest.

    Returns:
      The validated scenario.
    """
    if system not in SYSTEMS:
        raise ValueError(f"system: unknown system {system!r}; choose one of {SYSTEMS}")
    n = 10 if system == "k10" else 4
    if num_states is not None:
        if system != "k10":
            raise ValueError(f"num_states: only the random system 'k10' can be resized, "
                             f"not {system!r} (n = 4)")  # fmt: skip
        n = _checked_size("num_states", num_states)
    K = n if num_sensors is None else _checked_size("num_sensors", num_sensors)
    rng = np.random.default_rng(scenario_seed)
    Phi, Gamma, V = PHI1, GAMMA1, V1
    if system == "phi2":
        Phi = PHI2
    elif system == "phi3":
        Phi = PHI3
    elif system == "decoupled":
        Phi, Gamma, V = PHI2, np.eye(n), np.eye(n)
    elif system == "k10":
        A = rng.standard_normal((n, n))
        Phi = A * (K10_SPECTRAL_RADIUS / np.abs(np.linalg.eigvals(A)).max())
        Gamma, V = np.eye(n), np.eye(n)
    distance, elevation = channel.sensor_geometry(rng, K)
    g = channel.large_scale_gain(channel.path_loss_db(distance, elevation))
    fields: dict[str, Any] = dict(
        Phi=Phi,
        Gamma=Gamma,
        V=V,
        Q=0.01 * np.eye(n),
        R=0.01 * np.eye(n),
        C=np.eye(n)[np.arange(K) % n],
        sigma_w2=np.full(K, 0.1),
        g=g,
        p=np.full(K, 0.1),
        N0=10 ** (-174 / 10) * 1e-3,
        T=1e-3,
        eps=1e-5,
        rho=0.005,
        B_max=50e3,
        P1=_random_psd(rng, n),
        horizon=40,
        cost_threshold=100.0,
        unstable_steps=3,
        signal_variance="innovation",
    )
    fields.update(overrides)
    return make_scenario(dtype=dtype, **fields)


#: Largest num_sensors / num_states `paper_scenario` builds (model §2.3).
MAX_SYSTEM_SIZE = 1000


def _checked_size(name: str, value: Any) -> int:
    """`value` as a size in [1, MAX_SYSTEM_SIZE], else ValueError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name}: must be an integer in [1, {MAX_SYSTEM_SIZE}], got {value!r}")
    if not 1 <= value <= MAX_SYSTEM_SIZE:
        raise ValueError(f"{name}: must be in [1, {MAX_SYSTEM_SIZE}], got {value}")
    return int(value)


def dbm_per_hz_to_w(dbm: float) -> float:
    """Convert a PSD in dBm/Hz to W/Hz."""
    return 10 ** (dbm / 10) * 1e-3


def dbw_to_w(dbw: float) -> float:
    return 10 ** (dbw / 10)


def stack(scenarios: list[Scenario]) -> Scenario:
    """Stack scenarios with equal static fields along a new leading axis (for vmap)."""
    statics = {(s.horizon, s.unstable_steps, s.signal_variance) for s in scenarios}
    if len(statics) != 1:
        raise ValueError("stack: horizon, unstable_steps and signal_variance must agree")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *scenarios)
