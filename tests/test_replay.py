"""Replay buffer: ring wrap-around, uniform sampling of filled slots, traced mixing ratio."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipk_jax import replay

# Jitted once per module: eager mode would compile every small op separately.
insert = jax.jit(replay.insert)
sample = jax.jit(replay.sample, static_argnums=2)


def _example():
    return {"obs": jnp.zeros((3,), jnp.float32), "id": jnp.zeros((), jnp.int32)}


def _batch(ids):
    """Transitions whose fields all encode the item id (numpy: no per-op compiles)."""
    ids = np.asarray(ids, np.int32)
    return {"obs": np.stack([ids.astype(np.float32)] * 3, axis=-1), "id": ids}


def test_init_shapes_and_empty():
    buf = replay.init(_example(), capacity=7)
    assert buf.capacity == 7
    assert buf.data["obs"].shape == (7, 3) and buf.data["obs"].dtype == jnp.float32
    assert buf.data["id"].shape == (7,) and buf.data["id"].dtype == jnp.int32
    assert int(buf.size) == 0 and int(buf.insert_pos) == 0


def test_insert_wraps_around_and_caps_size():
    buf = replay.init(_example(), capacity=5)
    buf = insert(buf, _batch([1, 2, 3]))
    assert int(buf.size) == 3 and int(buf.insert_pos) == 3
    # This batch crosses the end: 4, 5 go to slots 3, 4; 6, 7 wrap to slots 0, 1.
    buf = insert(buf, _batch([4, 5, 6, 7]))
    np.testing.assert_array_equal(buf.data["id"], [6, 7, 3, 4, 5])
    np.testing.assert_array_equal(buf.data["obs"][:, 0], [6, 7, 3, 4, 5])
    assert int(buf.size) == 5 and int(buf.insert_pos) == 2
    # A full-capacity batch overwrites everything, starting at insert_pos.
    buf = insert(buf, _batch([10, 11, 12, 13, 14]))
    np.testing.assert_array_equal(buf.data["id"], [13, 14, 10, 11, 12])
    assert int(buf.size) == 5 and int(buf.insert_pos) == 2


def test_batch_larger_than_capacity_raises():
    buf = replay.init(_example(), capacity=4)
    with pytest.raises(ValueError, match="capacity 4"):
        replay.insert(buf, _batch([1, 2, 3, 4, 5]))
    with pytest.raises(ValueError, match="capacity"):
        insert(buf, _batch([1, 2, 3, 4, 5]))


def test_insert_rejects_mismatched_leading_dims():
    buf = replay.init(_example(), capacity=4)
    bad = {"obs": jnp.zeros((2, 3)), "id": jnp.zeros((3,), jnp.int32)}
    with pytest.raises(ValueError, match="leading"):
        replay.insert(buf, bad)


def test_sample_returns_only_filled_items():
    buf = replay.init(_example(), capacity=64)
    buf = insert(buf, _batch(np.arange(1, 11)))  # 10 of 64 slots filled, ids 1..10
    out = sample(buf, jax.random.key(0), 2000)
    ids = np.asarray(out["id"])
    assert ids.shape == (2000,)
    assert set(ids.tolist()) == set(range(1, 11))  # never an empty (id 0) slot, every item seen
    np.testing.assert_array_equal(out["obs"][:, 0], ids)  # fields stay aligned per row
    # Roughly uniform: each of the 10 items ~200 times.
    counts = np.bincount(ids, minlength=11)[1:]
    assert counts.min() > 120 and counts.max() < 280


def test_sample_mixed_traced_ratio_exact_counts_without_recompile():
    buf_a = replay.init(_example(), 32)
    buf_b = replay.init(_example(), 32)
    traces = []

    @jax.jit
    def mix(ratio, key):
        traces.append(None)
        a = replay.insert(buf_a, _batch(np.arange(1, 21)))  # 20 items, ids > 0
        b = replay.insert(buf_b, _batch(-np.arange(1, 9)))  # 8 items, ids < 0
        ratio = ratio * 1.0  # traced arithmetic: the ratio is not a Python constant
        return replay.sample_mixed(a, b, key, 16, ratio)

    for ratio, n_a in [(0.25, 4), (0.75, 12), (0.0, 0), (1.0, 16)]:
        batch, from_a = mix(jnp.float32(ratio), jax.random.key(1))
        ids = np.asarray(batch["id"])
        assert ids.shape == (16,)
        assert int(np.sum(ids > 0)) == n_a and int(np.sum(ids < 0)) == 16 - n_a
        np.testing.assert_array_equal(np.asarray(from_a), ids > 0)
        np.testing.assert_array_equal(np.asarray(from_a), np.arange(16) < n_a)
    assert len(traces) == 1


def test_vmap_over_buffers():
    @jax.jit
    def run(batches, keys):
        bufs = jax.vmap(lambda _: replay.init(_example(), 6))(jnp.arange(2))
        bufs = jax.vmap(replay.insert)(bufs, batches)
        bufs = jax.vmap(replay.insert)(bufs, batches)  # 8 items into capacity 6: wraps
        return bufs, jax.vmap(lambda b, k: replay.sample(b, k, 50))(bufs, keys)

    batches = _batch(np.array([[1, 2, 3, 4], [5, 6, 7, 8]]))
    bufs, out = run(batches, jax.random.split(jax.random.key(2), 2))
    np.testing.assert_array_equal(bufs.data["id"], [[3, 4, 3, 4, 1, 2], [7, 8, 7, 8, 5, 6]])
    np.testing.assert_array_equal(bufs.size, [6, 6])
    assert out["id"].shape == (2, 50)
    assert set(np.asarray(out["id"][0]).tolist()) <= {1, 2, 3, 4}
    assert set(np.asarray(out["id"][1]).tolist()) <= {5, 6, 7, 8}
