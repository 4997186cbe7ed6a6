"""Process-wide XLA settings for CPU runs: one explicit call, no import side effects."""

from __future__ import annotations

import os

#: Single-threaded Eigen: the loop's tiny batched matrix products run several times
#: faster on CPU than with Eigen's intra-op threads (README "Performance").
CPU_FLAGS = ("--xla_cpu_multi_thread_eigen=false",)


def configure_cpu(devices: int | None = None) -> str:
    """Set `XLA_FLAGS` for fast CPU runs; call it before JAX runs its first computation.

    Flags the user already set win: a flag whose name is in `XLA_FLAGS` is left alone.

    Args:
      devices: if given, split the host into this many CPU devices
        (`--xla_force_host_platform_device_count`), e.g. one per core for sharded sweeps.

    Returns:
      The resulting value of `XLA_FLAGS`.
    """
    flags = os.environ.get("XLA_FLAGS", "").split()
    wanted = list(CPU_FLAGS)
    if devices is not None:
        if isinstance(devices, bool) or not isinstance(devices, int) or devices < 1:
            raise ValueError(f"devices: must be an int >= 1, got {devices!r}")
        wanted.append(f"--xla_force_host_platform_device_count={devices}")
    present = {flag.split("=")[0] for flag in flags}
    flags += [flag for flag in wanted if flag.split("=")[0] not in present]
    os.environ["XLA_FLAGS"] = " ".join(flags)
    return os.environ["XLA_FLAGS"]
