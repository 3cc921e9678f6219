"""Shared fixtures. Compiled MJX functions are session-scoped so each compiles once per run,
and the persistent compilation cache lets later runs skip compiling altogether."""

from __future__ import annotations

import os

# mujoco reads MUJOCO_GL when it is first imported (by ipk_jax.envs below): EGL, software-rendered
# by Mesa where there is no GPU. CI may export another backend first.
os.environ.setdefault("MUJOCO_GL", "egl")

from ipk_jax import compile_cache

# Tests run short programs: compile time dominates, so trade some speed for faster compiles
# (the variable also reaches the CLI subprocesses of test_cli.py, which then share the cache).
os.environ.setdefault("IPK_JAX_FAST_COMPILE", "1")
compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))

import jax  # noqa: E402
import pytest  # noqa: E402

from ipk_jax.envs import ContinuumEnv, EnvConfig  # noqa: E402

BATCH = 8  # the one batch size the tests compile the batched env step for


@pytest.fixture(scope="session")
def env() -> ContinuumEnv:
    """The default (Mode I) env. Taken from the gymnasium wrapper, which keeps one ContinuumEnv per
    config and process, so tests/test_gym.py's single env runs the same jitted reset/step objects:
    each MJX program is traced and compiled (or loaded from the cache) once per run."""
    from ipk_jax.envs.gym_env import ContinuumGymEnv

    shared = ContinuumGymEnv().jax_env
    assert shared.config == EnvConfig()
    return shared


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
