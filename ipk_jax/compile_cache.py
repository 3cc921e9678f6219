"""JAX persistent compilation cache shared by the CLI, the benchmarks and the tests.

Compiling one MJX step of the robot takes 30-65 s on a small CPU; the cache makes every later
process that compiles the same program load it from disk instead.
"""
from __future__ import annotations

import os
import pathlib

DEFAULT_DIR = pathlib.Path(os.environ.get("IPK_JAX_CACHE", pathlib.Path.home() / ".cache" / "ipk_jax" / "xla"))


def configure_xla_flags() -> None:
    """Set XLA CPU flags before jax initialises its backend.

    The fusion emitters of XLA:CPU compile the MJX step far more slowly (and batched MJX
    programs sometimes not in minutes); the classic emitters are used instead.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_use_fusion_emitters=false").strip()


def enable(cache_dir: str | os.PathLike | None = None) -> pathlib.Path:
    """Turn on the persistent compilation cache (idempotent) and return its directory."""
    configure_xla_flags()
    import jax

    path = pathlib.Path(cache_dir or DEFAULT_DIR)
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
