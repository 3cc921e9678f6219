"""The profile's attribution of device time to the learner's parts (`ipk_jax.profiling`)."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp

from ipk_jax import profiling


def test_a_traced_call_sums_its_kernels_under_the_named_scopes_they_ran_in(tmp_path):
    def fn(x):
        with jax.named_scope("critic"):
            y = jnp.tanh(x @ x)
        with jax.named_scope("model_train"):
            z = jnp.sin(y @ x).sum()
        return z

    x = jnp.ones((300, 300))
    compiled = jax.jit(fn).lower(x).compile()
    parts = profiling.parts_by_op(profiling.program_text(compiled))
    assert {"critic", "model_train"} <= set(parts.values())
    assert profiling.program_parts([SimpleNamespace(epoch=compiled, evaluate=None)]) == parts
    out, summary = profiling.traced(lambda: compiled(x), tmp_path, parts, steps=1)
    assert float(out) == float(fn(x))
    assert {"critic", "model_train"} <= set(summary["by_part"])
    assert summary["kernels"] >= 2 and summary["by_part"]["critic"]["seconds"] > 0


def test_a_trace_that_cannot_be_read_keeps_the_result(tmp_path, monkeypatch):
    monkeypatch.setattr(profiling, "kernel_events", lambda trace_dir: (_ for _ in ()).throw(OSError("no trace")))
    out, summary = profiling.traced(lambda: jnp.arange(3) + 1, tmp_path, {}, steps=1)
    assert out.tolist() == [1, 2, 3] and "no trace" in summary["error"]
