"""Atomic file writes and the versions that results record.

A file is written to a temporary name beside its target and renamed
into place, so a killed process leaves either the complete old file, the complete new one,
or none — never a half-written one (the rename is atomic on POSIX file systems)."""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path
from typing import Any


def temporary_beside(path: Path) -> Path:
    """A temporary name in the directory of `path`, keeping its suffix (so that writers
    that infer a format from it, e.g. matplotlib, still do)."""
    return path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")


@contextlib.contextmanager
def atomic_target(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write; on success it is renamed to `path`, on an error it
    is removed and `path` is left as it was."""
    path = Path(path)
    tmp = temporary_beside(path)
    try:
        yield tmp
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def write_atomic(path: str | Path, data: bytes | str) -> None:
    """Write `data` (text as UTF-8) to `path` atomically."""
    with atomic_target(path) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)


#: Distributions whose versions every written result and checkpoint records.
RECORDED_PACKAGES = ("sc3jax", "jax", "jaxlib", "flax", "optax", "numpy")


def versions() -> dict[str, str]:
    """Installed versions of `RECORDED_PACKAGES` ("unknown" where one is not installed)."""
    found = {}
    for name in RECORDED_PACKAGES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "unknown"
    return found


def json_text(payload: Any, indent: int | None = 1) -> str:
    """`payload` as strict JSON: a non-finite number (a numerical failure, reported by the
    result's own fields such as `nonfinite`) becomes null, never a `NaN`/`Infinity` token
    that other JSON readers reject; NumPy scalars and arrays become numbers and lists."""
    return json.dumps(_finite_or_null(payload), indent=indent, allow_nan=False)


def _finite_or_null(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):  # NumPy / JAX
        return _finite_or_null(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
