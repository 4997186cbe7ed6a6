"""Device placement: a batch's leading axis sharded over every visible device.

One 1-D mesh over `jax.devices()` — the devices of this process, or of every process
after `jax.distributed.initialize` (`sc3jax.configure.initialize_distributed`) — along
which the sweep's grid points and `train_many`'s agents are split. The programs are
vmaps, so each device computes its own slice and no collective runs inside them; the
results come back to every host with `to_host`, and only process 0 writes files.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

#: The name of the mesh's one axis.
AXIS = "batch"


def batch_mesh() -> Mesh:
    """A 1-D mesh over every visible device (all processes after jax.distributed)."""
    return Mesh(np.array(jax.devices()), (AXIS,))


def local_mesh() -> Mesh:
    """A 1-D mesh over this process's own devices (e.g. both CPU cores after
    `configure_cpu(devices=2)`), for work that each process does whole."""
    return Mesh(np.array(jax.local_devices()), (AXIS,))


def spread_locally(tree: Any) -> Any:
    """`pad_leading` to a multiple of this process's device count, then constrain the
    leading axis over `local_mesh()` (inside a jitted function: XLA then runs each device's
    slice of the vmapped work there); the tree itself on one device."""
    mesh = local_mesh()
    if mesh.size == 1:
        return tree
    size = padded_size(jax.tree.leaves(tree)[0].shape[0], mesh)
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    return jax.lax.with_sharding_constraint(pad_leading(tree, size), sharding)


def padded_size(size: int, mesh: Mesh) -> int:
    """`size` rounded up to a multiple of the mesh's device count."""
    return math.ceil(size / mesh.size) * mesh.size


def shard_leading(tree: Any, mesh: Mesh) -> Any:
    """Place every leaf's leading axis across the mesh (its length must divide by
    `mesh.size`). In several processes every process passes the same values (as host
    copies: a device array cannot be put on other processes' devices; a typed key as its
    key data, wrapped again once placed)."""
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def place(leaf: Any) -> Any:
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            data = place(jax.random.key_data(leaf))
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(leaf))
        return jax.device_put(np.asarray(leaf), sharding)

    return jax.tree.map(place, tree)


def pad_leading(tree: Any, size: int) -> Any:
    """Repeat the last entry of every leaf's leading axis up to `size` (one shape per
    device count; the copies are computed and then dropped)."""

    def pad(leaf: Any) -> Any:
        extra = size - leaf.shape[0]
        if extra == 0:
            return leaf
        tail = jnp.repeat(leaf[-1:], extra, axis=0)
        return jnp.concatenate([leaf, tail], axis=0)

    return jax.tree.map(pad, tree)


def spread(tree: Any, mesh: Mesh) -> Any:
    """`pad_leading` to a multiple of the device count, then `shard_leading`."""
    size = jax.tree.leaves(tree)[0].shape[0]
    return shard_leading(pad_leading(tree, padded_size(size, mesh)), mesh)


def first(tree: Any, size: int) -> Any:
    """The first `size` entries of every leaf's leading axis (drops `spread`'s padding;
    a leaf of that length already is returned as it is, not copied)."""
    return jax.tree.map(lambda leaf: leaf if leaf.shape[0] == size else leaf[:size], tree)


def to_host(tree: Any) -> Any:
    """NumPy copies of a pytree of arrays on every process: `jax.device_get` in one
    process, `process_allgather` of the global arrays in several."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    return multihost_utils.process_allgather(tree, tiled=True)


def map_leading(fn: Callable, in_axes: Sequence[int | None] | None = None) -> Callable:
    """`jax.vmap(fn, in_axes)` over the leading axis of the arguments (`in_axes`: 0 or None
    per argument, default all 0), except that a leading axis of length 1 is dropped, `fn`
    runs once unbatched and its outputs get the axis back: the same values.

    Why: XLA:CPU (jaxlib 0.10.2) runs the loops of a vmapped program up to 13x slower
    when a batch axis has length 1 (the K = 10 planners' pivot-free `solve` on
    (1, 16, 60) systems 9x slower than on (16, 60); a short APG run with an mpc-teacher
    DAgger step 13x: `experiments/bench_batch_of_one.py`), and a block of one is what
    each device gets when n agents are spread over n devices.
    """

    def mapped(*args: Any) -> Any:
        axes = tuple(in_axes) if in_axes is not None else (0,) * len(args)
        batched = [arg for arg, axis in zip(args, axes, strict=True) if axis == 0]
        if jax.tree.leaves(batched)[0].shape[0] != 1:
            return jax.vmap(fn, in_axes=axes)(*args)
        squeezed = [jax.tree.map(lambda leaf: leaf[0], arg) if axis == 0 else arg
                    for arg, axis in zip(args, axes, strict=True)]  # fmt: skip
        return jax.tree.map(lambda leaf: jnp.asarray(leaf)[None], fn(*squeezed))

    return mapped


def map_blocks(fn: Callable, mesh: Mesh, in_axes: Sequence[int | None] | None = None) -> Callable:
    """`map_leading(fn, in_axes)` on each device's block of the leading axis: a `shard_map`
    over `mesh` (every device maps its own block, with no collective, as XLA partitions a
    sharded vmap), whose body sees the block's own length, so that a block of one runs
    unbatched. The batched arguments' leading axis must divide by `mesh.size` (`spread`
    pads it); the outputs are sharded like them, arguments with axis None replicated.
    """
    sharded, replicated = PartitionSpec(AXIS), PartitionSpec()
    specs = (sharded if in_axes is None
             else tuple(replicated if axis is None else sharded for axis in in_axes))  # fmt: skip
    # check_vma off: nothing is communicated, and a loop carry that starts from a constant
    # (e.g. an identity matrix) would otherwise need a `pcast` to vary over the devices
    return jax.shard_map(map_leading(fn, in_axes), mesh=mesh, in_specs=specs,
                         out_specs=sharded, check_vma=False)  # fmt: skip


def map_stack(
    fn: Callable, in_axes: Sequence[int | None] | None = None, mesh: Mesh | None = None
) -> Callable:
    """`fn` mapped over the leading axis of a stack: on `mesh`, each device its own block
    (`map_blocks`); without one, `map_leading`, and the inputs' placement decides."""
    return map_leading(fn, in_axes) if mesh is None else map_blocks(fn, mesh, in_axes)


def is_primary() -> bool:
    """Whether this process writes the files (process 0; always true in one process)."""
    return jax.process_index() == 0


def primary_says(flag: bool) -> bool:
    """Process 0's `flag` on every process (so that all take the same branch, e.g. skip
    a chunk that process 0 finds finished on disk)."""
    if jax.process_count() == 1:
        return flag
    return bool(multihost_utils.broadcast_one_to_all(np.asarray(flag)))


def primary_tree(tree: Any) -> Any:
    """Process 0's values of a pytree of arrays on every process (each passes a tree of the
    same shapes; in one process the tree itself)."""
    if jax.process_count() == 1:
        return tree
    return multihost_utils.broadcast_one_to_all(tree)


def primary_json(value: Any) -> Any:
    """Process 0's JSON-able `value` on every process (e.g. a run's history read from
    process 0's checkpoint): its JSON bytes, length first, broadcast as uint8 arrays."""
    if jax.process_count() == 1:
        return value
    data = np.frombuffer(json.dumps(value).encode(), dtype=np.uint8) if is_primary() else None
    size = int(primary_tree(np.asarray(0 if data is None else data.size, dtype=np.int64)))
    padded = np.zeros(size, np.uint8) if data is None else data
    return json.loads(np.asarray(primary_tree(padded)).tobytes().decode())


def barrier(name: str) -> None:
    """Wait until every process is here (no-op in one process), e.g. before process 0
    writes into a directory that the others have just checked."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)
