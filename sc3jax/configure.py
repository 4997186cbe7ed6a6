"""Process-wide settings, each one explicit call with no import side effects: XLA flags
for CPU runs, the persistent compilation cache, and joining a multi-process run."""

from __future__ import annotations

import os
from pathlib import Path

#: Single-threaded Eigen: the loop's tiny batched matrix products run several times
#: faster on CPU than with Eigen's intra-op threads (README "Performance"). No YNNPACK
#: fusions (an empty list of fusion types; jaxlib 0.10.2 runs with it, 0.9.2's library
#: names it): with them, a chunk of the K = 10 figure (APG training and evaluation) ran
#: about half as fast, and on two host devices its memory grew without bound while it
#: ran (`experiments/bench_xla_cpu.py`).
YNN_OFF = "--xla_cpu_experimental_ynn_fusion_type="
CPU_FLAGS = ("--xla_cpu_multi_thread_eigen=false", YNN_OFF)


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


def configure_compile_cache(directory: str | os.PathLike[str]) -> Path:
    """Keep compiled XLA programs in `directory` across processes (JAX's persistent
    compilation cache), so that a later run of the same program skips compilation (the
    paper's PPO agent: 39 s → 32 s of training on 2 CPU cores). JAX keys each entry by
    the program, the compile options and the jax/jaxlib versions; it is a cache, safe to
    delete. Call it before the first compilation.

    Args:
      directory: created if missing.

    Returns:
      The directory, resolved.

    Raises:
      ValueError: naming --compile-cache, when `directory` is a file or cannot be made.
    """
    import jax

    path = Path(directory).expanduser().resolve()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--compile-cache: must be a directory it can write, or 'none'; "
                         f"{path}: {err.strerror}") from None  # fmt: skip
    jax.config.update("jax_compilation_cache_dir", str(path))
    return path


def initialize_distributed(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join a multi-process JAX run (`jax.distributed.initialize`; CPU collectives by gloo),
    after which `jax.devices()` lists the devices of every process. Call it first, before
    any JAX computation, with the same `coordinator` and `num_processes` in every process.

    Args:
      coordinator: HOST:PORT of process 0's coordination service.
      num_processes: the number of processes, >= 1.
      process_id: this process's index in [0, num_processes).

    Raises:
      ValueError: naming the argument, for a malformed address or an index out of range.
    """
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--coordinator: must be HOST:PORT with PORT in [1, 65535], "
                         f"got {coordinator!r}")  # fmt: skip
    if isinstance(num_processes, bool) or not isinstance(num_processes, int) or num_processes < 1:
        raise ValueError(f"--num-processes: must be an integer >= 1, got {num_processes!r}")
    if (
        isinstance(process_id, bool)
        or not isinstance(process_id, int)
        or not (0 <= process_id < num_processes)
    ):
        raise ValueError(f"--process-id: must be an integer in [0, {num_processes - 1}], "
                         f"got {process_id!r}")  # fmt: skip
    import jax  # here, not at the top: configure_cpu must run before jax is imported

    jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)
