"""Shared fixtures. Compiled MJX functions are session-scoped so each compiles once per run,
and the persistent compilation cache lets later runs skip compiling altogether."""
from __future__ import annotations

import os

from ipk_jax import compile_cache

compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))

import jax  # noqa: E402
import pytest  # noqa: E402

from ipk_jax.envs import ContinuumEnv, EnvConfig  # noqa: E402

BATCH = 8  # the one batch size the tests compile the batched env step for


@pytest.fixture(scope="session")
def env() -> ContinuumEnv:
    return ContinuumEnv(EnvConfig())


@pytest.fixture(scope="session")
def reset(env):
    return env.jit_reset


@pytest.fixture(scope="session")
def step(env):
    return env.jit_step


@pytest.fixture(scope="session")
def batch_reset(env):
    return jax.jit(jax.vmap(env.reset))


@pytest.fixture(scope="session")
def batch_step(env):
    return jax.jit(jax.vmap(env.step))
