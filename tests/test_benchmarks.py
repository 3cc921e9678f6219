"""The benchmarks' own parsing: what `train_sps.py --profile` reads back from a trace."""

import importlib.util
import pathlib

import jax
import jax.numpy as jnp

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "train_sps.py"


def load_train_sps():
    spec = importlib.util.spec_from_file_location("train_sps", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_trace_summary_finds_the_traced_program(tmp_path):
    """A CPU trace of a small jitted program: its summary lists that program's spans among the
    host's (a CPU has no device planes, so no busy fraction)."""
    train_sps = load_train_sps()

    @jax.jit
    def traced_matmul_probe(x):
        return jnp.sin(x) @ x

    x = jnp.ones((64, 64))
    traced_matmul_probe(x).block_until_ready()
    jax.profiler.start_trace(tmp_path)
    for _ in range(3):
        traced_matmul_probe(x).block_until_ready()
    jax.profiler.stop_trace()

    summary = train_sps.trace_summary(tmp_path, wall_s=1.0, top=100_000)
    ops = {op["op"]: op for op in summary["top_ops"]}
    assert summary["device_busy_fraction"] is None
    probe = [name for name in ops if "traced_matmul_probe" in name]
    assert probe, sorted(ops)[:20]
    assert all(ops[name]["calls"] >= 1 and ops[name]["seconds"] > 0 for name in probe)
