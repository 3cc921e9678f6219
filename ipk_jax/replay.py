"""Ring-buffer replay memory as pure JAX functions over a pytree state.

The buffer is an explicit value (no hidden mutation) so it can live inside a
jitted training step, be carried through ``lax.scan`` and be ``vmap``-ed over
seeds. Capacity is the static leading dimension of every leaf of ``data``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

PyTree = Any


@struct.dataclass
class ReplayBuffer:
    """Fixed-capacity ring buffer.

    ``data`` holds one array per transition field with a leading capacity
    axis; ``insert_pos`` is the next slot to write; ``size`` is how many slots
    hold real data (it saturates at capacity).
    """

    data: PyTree
    insert_pos: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        """Static capacity, read from the leading axis of the data leaves."""
        return _leading_dim(self.data, "ReplayBuffer.data")


def _leading_dim(tree: PyTree, what: str) -> int:
    """Common static leading dimension of all leaves (ValueError if they disagree)."""
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        raise ValueError(f"{what} has no array leaves")
    dims = {jnp.shape(leaf)[0] if jnp.ndim(leaf) > 0 else None for leaf in leaves}
    if len(dims) != 1 or None in dims:
        raise ValueError(f"{what}: all leaves need the same leading axis, got leading dims {sorted(map(str, dims))}")
    return int(dims.pop())


def init(example_transition: PyTree, capacity: int) -> ReplayBuffer:
    """Empty buffer shaped like one (unbatched) example transition.

    The example only fixes shapes and dtypes; its values are ignored.
    """
    if not isinstance(capacity, int) or capacity <= 0:
        raise ValueError(f"capacity must be a positive int, got {capacity!r}")
    data = jax.tree_util.tree_map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), dtype=jnp.asarray(x).dtype),
        example_transition,
    )
    return ReplayBuffer(
        data=data,
        insert_pos=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )


def check_insert_batch(buffer: ReplayBuffer, batch: PyTree) -> int:
    """Rows in an insert batch, after checking (at trace time) that it fits the buffer."""
    n = _leading_dim(batch, "insert batch")
    if n > buffer.capacity:
        raise ValueError(f"insert batch of {n} transitions is larger than the buffer capacity {buffer.capacity}")
    if jax.tree_util.tree_structure(batch) != jax.tree_util.tree_structure(buffer.data):
        raise ValueError(
            "insert batch structure differs from the buffer's: "
            f"{jax.tree_util.tree_structure(batch)} vs {jax.tree_util.tree_structure(buffer.data)}"
        )
    return n


def insert(buffer: ReplayBuffer, batch: PyTree) -> ReplayBuffer:
    """Write a batch (leading batch axis) at ``insert_pos``, wrapping around.

    Slots are computed modulo capacity, so a batch that crosses the end of
    the buffer overwrites the oldest items at the start. A batch larger than
    the capacity would overwrite itself, so it is rejected at trace time.
    """
    capacity = buffer.capacity
    n = check_insert_batch(buffer, batch)
    slots = (buffer.insert_pos + jnp.arange(n, dtype=jnp.int32)) % capacity
    data = jax.tree_util.tree_map(lambda d, b: d.at[slots].set(jnp.asarray(b, d.dtype)), buffer.data, batch)
    return ReplayBuffer(
        data=data,
        insert_pos=((buffer.insert_pos + n) % capacity).astype(jnp.int32),
        size=jnp.minimum(buffer.size + n, capacity).astype(jnp.int32),
    )


def insert_valid(buffer: ReplayBuffer, batch: PyTree, valid: jax.Array, capacity=None) -> ReplayBuffer:
    """Ring-buffer insert of only the rows where ``valid`` is True, written contiguously.

    ``batch`` must have the buffer's structure (for a rollout dict, pick the buffer's keys:
    ``{k: tr[k] for k in buffer.data}``); a Mapping with extra keys is trimmed to them.
    Invalid rows are scattered out of bounds and dropped; ``insert_pos`` and ``size``
    advance by the number of valid rows. The batch may not exceed the capacity.
    ``capacity`` (may be traced, at most the static one): the ring's size, so that runs of
    different buffer sizes share one compiled program; None: the static capacity.
    """
    capacity = buffer.capacity if capacity is None else jnp.minimum(jnp.asarray(capacity, jnp.int32), buffer.capacity)
    if isinstance(batch, Mapping) and isinstance(buffer.data, Mapping):
        batch = {k: batch[k] for k in buffer.data}
    n = check_insert_batch(buffer, batch)
    valid = jnp.asarray(valid, bool).reshape((n,))
    offset = jnp.cumsum(valid.astype(jnp.int32)) - 1
    slots = jnp.where(valid, (buffer.insert_pos + offset) % capacity, buffer.capacity)
    count = jnp.sum(valid.astype(jnp.int32))
    data = jax.tree_util.tree_map(
        lambda d, b: d.at[slots].set(jnp.asarray(b, d.dtype), mode="drop"), buffer.data, batch
    )
    return ReplayBuffer(
        data=data,
        insert_pos=((buffer.insert_pos + count) % capacity).astype(jnp.int32),
        size=jnp.minimum(buffer.size + count, capacity).astype(jnp.int32),
    )


def sample_indices(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> jax.Array:
    """Uniform slot indices over the filled part ``[0, size)``.

    An empty buffer yields index 0 (zeros): callers must not train before
    inserting, but the function stays total so it can be traced.
    """
    high = jnp.maximum(buffer.size, 1)
    return jax.random.randint(key, (batch_size,), 0, high, dtype=jnp.int32)


def gather(buffer: ReplayBuffer, indices: jax.Array) -> PyTree:
    """Transitions at the given slot indices."""
    return jax.tree_util.tree_map(lambda d: d[indices], buffer.data)


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> PyTree:
    """A uniform batch (with replacement) of ``batch_size`` filled transitions.

    ``batch_size`` must be static (a Python int) so the output shape is fixed.
    """
    return gather(buffer, sample_indices(buffer, key, batch_size))


def mixed_mask(batch_size: int, ratio_a: jax.Array) -> jax.Array:
    """Row mask: the first ``round(ratio_a * batch_size)`` rows are True (from buffer a).

    ``ratio_a`` may be traced; it is clipped to [0, 1].
    """
    n_a = jnp.round(jnp.clip(ratio_a, 0.0, 1.0) * batch_size).astype(jnp.int32)
    return jnp.arange(batch_size, dtype=jnp.int32) < n_a


def sample_mixed(
    buf_a: ReplayBuffer,
    buf_b: ReplayBuffer,
    key: jax.Array,
    batch_size: int,
    ratio_a: jax.Array,
) -> tuple[PyTree, jax.Array]:
    """A batch of static size ``batch_size`` mixing two buffers by a (traced) ratio.

    A traced ratio cannot set an array shape, so we draw ``batch_size`` rows
    from each buffer and pick per row with a mask: the first
    ``round(ratio_a * batch_size)`` rows come from ``buf_a``, the rest from
    ``buf_b``. Both buffers must hold the same transition structure.

    Returns ``(batch, from_a)`` where ``from_a`` is the boolean row mask.
    """
    key_a, key_b = jax.random.split(key)
    batch_a = sample(buf_a, key_a, batch_size)
    batch_b = sample(buf_b, key_b, batch_size)
    from_a = mixed_mask(batch_size, ratio_a)

    def pick(x_a, x_b):
        m = from_a.reshape((batch_size,) + (1,) * (x_a.ndim - 1))
        return jnp.where(m, x_a, x_b)

    return jax.tree_util.tree_map(pick, batch_a, batch_b), from_a
