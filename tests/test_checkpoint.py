"""Checkpoints: bit-identical round trips (typed keys included), pruning, crash safety, clear errors."""

from __future__ import annotations

import os

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipk_jax import checkpoint as ckpt


@flax.struct.dataclass
class Inner:
    key: jax.Array  # typed key array, key<fry>
    rbg_key: jax.Array  # another impl, to check the impl is kept
    count: jax.Array  # int32 counter
    done: jax.Array  # bool


@flax.struct.dataclass
class State:
    inner: Inner
    params: dict
    step: jax.Array
    empty: jax.Array  # zero-size: orbax cannot store it, the manifest does
    host: np.ndarray  # numpy leaf stays numpy
    lr: float = flax.struct.field(pytree_node=False, default=3e-4)


def make_state(seed: int = 0) -> State:
    k = jax.random.key(seed)
    k1, k2 = jax.random.split(k)
    w = jax.random.normal(k1, (4, 3), dtype=jnp.float32)
    # values that a lossy round trip would change: nan payload, -0.0, subnormal, extremes
    special = jnp.array([jnp.nan, -0.0, 1e-45, jnp.finfo(jnp.float32).max, -jnp.inf], jnp.float32)
    return State(
        inner=Inner(
            key=jax.random.split(k2, 5),
            rbg_key=jax.random.key(seed + 1, impl="rbg"),
            count=jnp.array([0, 7, -3, 2**31 - 1], jnp.int32),
            done=jnp.array([[True, False], [False, True]]),
        ),
        params={"w": w, "b": special, "half": w.astype(jnp.bfloat16), "u8": jnp.arange(5, dtype=jnp.uint8)},
        step=jnp.int32(123),
        empty=jnp.zeros((0, 3), jnp.float32),
        host=np.arange(6, dtype=np.int64).reshape(2, 3),
    )


def raw_leaves(tree) -> list[tuple[str, str, tuple, bytes]]:
    """Path, dtype, shape and raw bytes of every leaf (key data for keys): equal means bit-identical."""
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        dtype = str(leaf.dtype)
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        arr = np.asarray(leaf)
        out.append((jax.tree_util.keystr(path), dtype, arr.shape, arr.tobytes()))
    return out


def test_round_trip_bit_identical(tmp_path):
    state = make_state()
    meta = {"epoch": 4, "env_steps": 4000, "config_hash": "abc123"}
    path = ckpt.save(tmp_path, 10, state, meta)
    assert path == tmp_path / "10" and ckpt.latest_step(tmp_path) == 10

    restored, got_meta = ckpt.restore(tmp_path, make_state(seed=99))  # template with other values
    assert got_meta == meta
    assert raw_leaves(restored) == raw_leaves(state)
    assert restored.lr == state.lr
    assert restored.inner.key.dtype == state.inner.key.dtype  # key<fry>
    assert str(jax.random.key_impl(restored.inner.rbg_key)) == "rbg"
    assert isinstance(restored.host, np.ndarray) and isinstance(restored.step, jax.Array)
    # random streams continue identically
    a = jax.random.normal(jax.random.fold_in(state.inner.key[2], 1), (8,))
    b = jax.random.normal(jax.random.fold_in(restored.inner.key[2], 1), (8,))
    assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    assert np.array_equal(jax.random.bits(state.inner.rbg_key, (4,)), jax.random.bits(restored.inner.rbg_key, (4,)))


def test_restore_into_abstract_template(tmp_path):
    state = make_state()
    state = state.replace(host=np.zeros((2, 3), np.int32))  # eval_shape cannot express int64 without x64
    ckpt.save(tmp_path, 1, state)
    template = jax.eval_shape(lambda: state)
    restored, meta = ckpt.restore(tmp_path, template)
    assert meta == {}
    assert raw_leaves(restored) == raw_leaves(state)
    assert jnp.issubdtype(restored.inner.key.dtype, jax.dtypes.prng_key)


def test_keep_prunes_oldest(tmp_path):
    state = make_state()
    for step in (1, 2, 3, 4, 5):
        ckpt.save(tmp_path, step, state, {"step": step}, keep=2)
    assert ckpt.all_steps(tmp_path) == [4, 5]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["4", "5"]
    assert ckpt.restore(tmp_path, state, step=4)[1] == {"step": 4}
    with pytest.raises(ckpt.CheckpointNotFoundError, match="step 2"):
        ckpt.restore(tmp_path, state, step=2)


def test_incomplete_and_tmp_dirs_are_ignored(tmp_path):
    state = make_state()
    ckpt.save(tmp_path, 5, state, {"step": 5})
    # a crash mid-write: a tmp dir with part of a checkpoint, and a step-named dir without COMMITTED
    (tmp_path / "tmp-9-4242" / "state").mkdir(parents=True)
    (tmp_path / "tmp-9-4242" / "metadata.json").write_text("{}")
    (tmp_path / "7" / "state").mkdir(parents=True)
    (tmp_path / "7" / "manifest.json").write_text("{trunc")
    assert ckpt.latest_step(tmp_path) == 5
    assert ckpt.restore(tmp_path, state)[1] == {"step": 5}
    ckpt.save(tmp_path, 6, state)  # the next save clears leftovers of crashed saves
    assert not (tmp_path / "tmp-9-4242").exists()
    assert ckpt.latest_step(tmp_path) == 6


def test_failed_save_leaves_previous_latest(tmp_path, monkeypatch):
    state = make_state()
    ckpt.save(tmp_path, 1, state)

    def crash(_):
        raise RuntimeError("simulated crash before commit")

    monkeypatch.setattr(ckpt, "_fsync_tree", crash)
    with pytest.raises(RuntimeError, match="simulated"):
        ckpt.save(tmp_path, 2, state)
    assert ckpt.latest_step(tmp_path) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["1"]


def test_overwrite_same_step(tmp_path):
    ckpt.save(tmp_path, 3, make_state(0), {"v": 0})
    ckpt.save(tmp_path, 3, make_state(1), {"v": 1})
    restored, meta = ckpt.restore(tmp_path, make_state(0))
    assert meta == {"v": 1} and raw_leaves(restored) == raw_leaves(make_state(1))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["3"]
    assert ckpt.read_metadata(tmp_path) == {"v": 1}


def test_no_checkpoint_raises(tmp_path):
    assert ckpt.latest_step(tmp_path) is None
    assert ckpt.latest_step(tmp_path / "missing") is None
    with pytest.raises(ckpt.CheckpointNotFoundError, match="no complete checkpoint"):
        ckpt.restore(tmp_path, make_state())


def test_mismatching_template_names_the_leaf(tmp_path):
    state = make_state()
    ckpt.save(tmp_path, 1, state)

    bad_shape = state.replace(params={**state.params, "w": jnp.zeros((4, 4), jnp.float32)})
    with pytest.raises(ckpt.CheckpointMismatchError, match=r"\.params\['w'\].*float32\[4, 3\].*float32\[4, 4\]"):
        ckpt.restore(tmp_path, bad_shape)

    bad_dtype = state.replace(step=jnp.float32(0))
    with pytest.raises(ckpt.CheckpointMismatchError, match=r"\.step: checkpoint int32\[\], template float32\[\]"):
        ckpt.restore(tmp_path, bad_dtype)

    bad_key = state.replace(inner=state.inner.replace(rbg_key=jax.random.key(0)))  # fry instead of rbg
    with pytest.raises(ckpt.CheckpointMismatchError, match=r"rbg_key.*key<rbg>.*key<fry>"):
        ckpt.restore(tmp_path, bad_key)

    extra = state.replace(params={**state.params, "new": jnp.zeros(2)})
    with pytest.raises(ckpt.CheckpointMismatchError, match=r"in template but not in checkpoint.*params\['new'\]"):
        ckpt.restore(tmp_path, extra)

    with pytest.raises(ckpt.CheckpointMismatchError, match="in checkpoint but not in template"):
        ckpt.restore(tmp_path, {"w": jnp.zeros((4, 3))})


def test_save_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="step"):
        ckpt.save(tmp_path, -1, make_state())
    with pytest.raises(ValueError, match="keep"):
        ckpt.save(tmp_path, 1, make_state(), keep=0)
    assert os.listdir(tmp_path) == []
