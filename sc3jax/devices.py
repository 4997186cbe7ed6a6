"""Device placement: a batch's leading axis sharded over every visible device.

One 1-D mesh over `jax.devices()` — the devices of this process, or of every process
after `jax.distributed.initialize` (`sc3jax.configure.initialize_distributed`) — along
which the sweep's grid points and `train_many`'s agents are split. The programs are
vmaps, so each device computes its own slice and no collective runs inside them; the
results come back to every host with `to_host`, and only process 0 writes files.
"""

from __future__ import annotations

import math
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


def padded_size(size: int, mesh: Mesh) -> int:
    """`size` rounded up to a multiple of the mesh's device count."""
    return math.ceil(size / mesh.size) * mesh.size


def shard_leading(tree: Any, mesh: Mesh) -> Any:
    """Place every leaf's leading axis across the mesh (its length must divide by
    `mesh.size`). In several processes every process passes the same values."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec(AXIS)))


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


def is_primary() -> bool:
    """Whether this process writes the files (process 0; always true in one process)."""
    return jax.process_index() == 0


def primary_says(flag: bool) -> bool:
    """Process 0's `flag` on every process (so that all take the same branch, e.g. skip
    a chunk that process 0 finds finished on disk)."""
    if jax.process_count() == 1:
        return flag
    return bool(multihost_utils.broadcast_one_to_all(np.asarray(flag)))
